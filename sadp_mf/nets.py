"""The approximators of SADP: critic (eq. 41), actor (eq. 46), disturbance (eq. 60), constraint cost (eq. 62),
and the learned dynamics model of the model-free mode.

Inputs are scaled by fixed constants (the state box, the input and disturbance bounds) so that every network sees
values of order one; the scales are buffers of the module, saved with it.
"""

from __future__ import annotations

import contextlib

import torch
from torch import nn

from sadp_mf.plants.base import StateBox
from sadp_mf.sadp.constraint import cbf_weights, safe_cost

_ACT = {"tanh": nn.Tanh, "relu": nn.ReLU, "elu": nn.ELU, "softplus": nn.Softplus}


def mlp(n_in: int, hidden: list[int], n_out: int, activation: str = "tanh") -> nn.Sequential:
    """A feed-forward net n_in -> hidden... -> n_out with the given hidden activation and a linear output."""
    layers: list[nn.Module] = []
    d = n_in
    for h in hidden:
        layers += [nn.Linear(d, h), _ACT[activation]()]
        d = h
    layers.append(nn.Linear(d, n_out))
    return nn.Sequential(*layers)


def tangent(net: nn.Sequential, z: torch.Tensor, dz: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """net(z) and its derivative along dz, by forward mode written out layer by layer (one autograd pass then
    fits both: half the time of differentiating a gradient, measured). z, dz: (B, d) -> (B, out), (B, out)."""
    for layer in net:
        if isinstance(layer, nn.Linear):
            z, dz = layer(z), dz @ layer.weight.T
        elif isinstance(layer, nn.Tanh):
            z = torch.tanh(z)
            dz = (1.0 - z**2) * dz
        elif isinstance(layer, nn.ReLU):
            z, dz = torch.relu(z), dz * (z > 0)
        elif isinstance(layer, nn.ELU):
            z, dz = layer(z), dz * torch.where(z > 0, 1.0, torch.exp(z.clamp(max=0.0)))
        elif isinstance(layer, nn.Softplus):
            z, dz = layer(z), dz * torch.sigmoid(z)
        else:
            raise TypeError(f"tangent: no derivative for {type(layer).__name__}")
    return z, dz


class _Scaled(nn.Module):
    def __init__(self, scale: torch.Tensor):
        super().__init__()
        self.register_buffer("scale", scale.to(torch.get_default_dtype()))


def quadratic_features(z: torch.Tensor) -> torch.Tensor:
    """[z, z_i z_j for i <= j]: (B, d) -> (B, d + d (d + 1) / 2)."""
    i, j = torch.triu_indices(z.shape[-1], z.shape[-1])
    return torch.cat([z, z[..., i] * z[..., j]], -1)


class Critic(_Scaled):
    """Action- and disturbance-dependent value V(x, u, w) (eq. 41). x: (B, n), u: (B, m), w: (B, k) -> (B,).

    With ``features="quadratic"`` the hidden layer sees the scaled inputs and their pairwise products: values of a
    quadratic cost on a nearly linear plant are nearly quadratic, and this makes a 16-unit critic accurate to
    about 1 % instead of about 10 % (measured on the AUV; docs/history.md).
    """

    def __init__(self, scale: torch.Tensor, hidden: list[int], activation: str = "tanh", features: str = "linear"):
        super().__init__(scale)
        d = scale.numel()
        self.quadratic = features == "quadratic"
        self.net = mlp(d + d * (d + 1) // 2 if self.quadratic else d, hidden, 1, activation)

    def features(self, x, u, w):
        """The hidden layer's input: scaled (x, u, w) and, with quadratic features, their products. (B, F)."""
        z = torch.cat([x, u, w], -1).to(self.scale.dtype) / self.scale  # in the network's precision
        return quadratic_features(z) if self.quadratic else z

    def head(self, z):
        """V from precomputed ``features``: (B, F) -> (B,). A regression reuses the features of its samples."""
        return self.net(z).squeeze(-1)

    def forward(self, x, u, w):
        return self.head(self.features(x, u, w)).to(x.dtype)  # eq. (41)

    def action_tangents(self, x, u, w) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """The net's output y and its derivative dy/du_j for each input j (``tangent``), in the network's
        precision: m pairs of (B, out)."""
        z = torch.cat([x, u, w], -1).to(self.scale.dtype) / self.scale
        feats = quadratic_features(z) if self.quadratic else z  # as ``features``
        a, b = torch.triu_indices(z.shape[-1], z.shape[-1])
        n, m = x.shape[-1], u.shape[-1]
        pairs = []
        for j in range(m):
            dz = torch.zeros_like(z)
            dz[:, n + j] = 1.0 / self.scale[n + j]
            if self.quadratic:  # d(z_a z_b) = dz_a z_b + z_a dz_b
                dz = torch.cat([dz, dz[:, a] * z[:, b] + z[:, a] * dz[:, b]], -1)
            pairs.append(tangent(self.net, feats, dz))
        return pairs

    def output_slopes(self, x, u, w) -> torch.Tensor:
        """d net / du for every output of the net, (B, out, m), in the network's precision, differentiable in the
        weights (``tangent``)."""
        return torch.stack([dy for _, dy in self.action_tangents(x, u, w)], -1)

    def action_slope(self, x, u, w) -> torch.Tensor:
        """dV/du (B, m) (``output_slopes`` of the one output)."""
        return self.output_slopes(x, u, w)[:, 0]


class ConstraintCost(Critic):
    """Constraint-cost network J_c(x, u, w) (eq. 62), fitted to the N_c-step rollouts of eq. (64).

    ``head="value"``: the critic's form, the net outputs J_c itself. ``head="sequence"``: the net outputs the
    rollout's sequence h(x_{t+1}), ..., h(x_{t+N_c}) and J_c is computed from it and h(x_t) by the CBF aggregate
    of sadp/constraint.py: the max over the horizon, a kink a value head smooths away where the peak of h moves
    from one step to another, is then exact (h's own kinks, |psi| and the switch between psi and r, are still
    the net's to learn). x: (B, n), u: (B, m), w: (B, k) -> J_c (B,).
    """

    def __init__(
        self,
        scale: torch.Tensor,
        hidden: list[int],
        activation: str = "tanh",
        features: str = "linear",
        *,
        head: str = "value",
        box: StateBox | None = None,
        horizon: int = 1,
        gamma_c: float = 1.0,
        temperature: float = 1.0,
        level: float = 0.0,
    ):
        super().__init__(scale, hidden, activation, features)
        if head not in ("value", "sequence"):
            raise ValueError(f"head {head!r}: expected value or sequence")
        self.sequence = head == "sequence"
        if self.sequence:
            if box is None:
                raise ValueError("the sequence head needs the state box")
            self.net[-1] = nn.Linear(self.net[-1].in_features, horizon)  # h(x_{t+1}) .. h(x_{t+N_c})
            self.box, self.gamma_c, self.temperature, self.level = box, gamma_c, temperature, level

    def head(self, z):
        """The net's output from precomputed ``features``: J_c (B,) or the h sequence (B, N_c)."""
        y = self.net(z)
        return y if self.sequence else y.squeeze(-1)

    def value(self, z, x):
        """J_c from the features z of (x, u, w) and the state x: (B,), in the network's precision."""
        if not self.sequence:
            return self.head(z)
        h0 = self.box.h(x).to(z.dtype)
        return safe_cost(h0, self.head(z), self.gamma_c, self.temperature, self.level)  # eq. (64), constraint.py

    def forward(self, x, u, w):
        return self.value(self.features(x, u, w), x).to(x.dtype)  # eq. (62)

    def sequence_slopes(self, x, u, w) -> torch.Tensor:
        """The sequence head's action slopes d h(x_{t+l}) / du, (B, N_c, m), in the network's precision."""
        if not self.sequence:
            raise ValueError("sequence_slopes needs the sequence head")
        return self.output_slopes(x, u, w)

    def head_and_slope(self, x, u, w) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The head's output (J_c (B,) or the h sequence (B, N_c)), J_c (B,) and its action slope dJ_c/du (B, m),
        in the network's precision, differentiable in the weights (``tangent``)."""
        out = jc = None
        slopes = []
        for y, dy in self.action_tangents(x, u, w):
            if self.sequence:  # J_c = tau logsumexp(residual / tau): its derivative weighs the steps by softmax
                h0 = self.box.h(x).to(y.dtype)
                jc = safe_cost(h0, y, self.gamma_c, self.temperature, self.level)  # eq. (64)
                residual = y - cbf_weights(y.shape[-1], self.gamma_c, y.dtype) * (h0.unsqueeze(-1) - self.level)
                slopes.append((torch.softmax(residual / self.temperature, -1) * dy).sum(-1))
                out = y
            else:
                out, jc = y.squeeze(-1), y.squeeze(-1)
                slopes.append(dy.squeeze(-1))
        return out, jc, torch.stack(slopes, -1)


class Actor(_Scaled):
    """Deterministic policy u(x) = u_bar * tanh(net(x) - net(0)) (eq. 46): the input bound is hard by
    construction, and u(0) = 0, so the origin stays an equilibrium of the nominal closed loop whatever the
    weights (without it a 16-unit actor leaves a steady-state offset of about 0.02 rad).

    With ``odd``, u(x) = u_bar * tanh((net(x) - net(-x)) / 2): odd by construction, u(-x) = -u(x), the law of
    an odd plant's optimum (f(-x, -u) = -f(x, u), as the AUV's) and zero at the origin without the centring.

    x: (B, n) -> u: (B, m).
    """

    def __init__(
        self,
        x_scale: torch.Tensor,
        bound: torch.Tensor,
        hidden: list[int],
        activation: str = "relu",
        *,
        odd: bool = False,
    ):
        super().__init__(x_scale)
        # in the dtype given (float64): 0.79 rounded to float32 is 0.79000002, above the input bound it stands for
        self.register_buffer("bound", bound.clone())
        self.net = mlp(x_scale.numel(), hidden, bound.numel(), activation)
        self.odd = odd
        if odd:
            self.centred = False

    centred = True
    _offset: tuple[torch.Tensor, bool] | None = None  # (net(0), grad mode it was computed in), in offset_once

    @contextlib.contextmanager
    def offset_once(self):
        """Within the block net(0) is computed once and shared by every call (one graph node, the same value):
        a rollout of T steps then costs T evaluations of the net, not 2 T. The weights must not change inside
        (no optimiser step, no copy of the actor used in its place); a call in another grad mode than the
        block's start computes net(0) afresh; nested blocks restore the outer one's."""
        outer = self._offset
        if self.centred:
            zero = torch.zeros(1, self.scale.numel(), dtype=self.bound.dtype)
            self._offset = (self.net(zero), torch.is_grad_enabled())
        try:
            yield self
        finally:
            self._offset = outer

    def preactivation(self, x):
        """The output before the saturation, (B, m)."""
        if self.odd:  # (net(z) - net(-z)) / 2 in one call of the net
            z = x / self.scale
            y = self.net(torch.cat([z, -z]))
            return 0.5 * (y[: x.shape[0]] - y[x.shape[0] :])
        y = self.net(x / self.scale)
        if self.centred:
            shared = self._offset
            if shared is not None and shared[1] == torch.is_grad_enabled():
                y = y - shared[0]
            else:
                y = y - self.net(torch.zeros_like(x[:1]))
        return y

    def forward(self, x):
        return self.bound * torch.tanh(self.preactivation(x))  # eq. (46), zeta = u_bar * tanh


class Disturbance(Actor):
    """Disturbance policy w(x) = w_m * tanh(net(x)) (eq. 60), bounded by omega_m. x: (B, n) -> w: (B, k)."""

    centred = False


class DynamicsEnsemble(nn.Module):
    """Learned model x_{t+1} = x_t + mean_e [L_e(z) + MLP_e(z)] * dx_scale, z = (x, u, w) / in_scale.

    Each member has a linear skip (the plant is nearly linear over a control period) plus an MLP for the rest.
    The prediction is the ensemble mean; the spread across members is available as an uncertainty estimate.
    The members' weights are stored stacked, (E, out, in) per layer, so that all members run in one batched
    matrix product per layer (a rollout of T steps is T small products per layer, not T * E, and no stacking
    per call); they are initialised as E separate ``nn.Linear`` layers would be.
    """

    def __init__(
        self, in_scale: torch.Tensor, dx_scale: torch.Tensor, hidden: list[int], members: int, activation: str = "tanh"
    ):
        super().__init__()
        self.register_buffer("in_scale", in_scale.to(torch.get_default_dtype()))
        self.register_buffer("dx_scale", dx_scale.to(torch.get_default_dtype()))
        n_in, n_out = in_scale.numel(), dx_scale.numel()
        skips = [nn.Linear(n_in, n_out) for _ in range(members)]  # the members' layers, in nn.Linear's init
        nets = [mlp(n_in, hidden, n_out, activation) for _ in range(members)]

        def stacked(layers: list[nn.Linear]) -> tuple[nn.Parameter, nn.Parameter]:
            W = torch.stack([m.weight.detach() for m in layers])  # (E, out, in)
            b = torch.stack([m.bias.detach() for m in layers]).unsqueeze(1)  # (E, 1, out)
            return nn.Parameter(W), nn.Parameter(b)

        self.skip_weight, self.skip_bias = stacked(skips)
        self.weights, self.biases = nn.ParameterList(), nn.ParameterList()
        for k in range(0, len(nets[0]), 2):  # Linear, activation, ..., Linear
            W, b = stacked([net[k] for net in nets])
            self.weights.append(W)
            self.biases.append(b)
        self.activation = _ACT[activation]()
        self.members = members

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # a checkpoint from before the members' weights were stacked (one nn.Linear per member and layer:
        # linear.E.weight, nets.E.L.weight): stacked here, so that older runs still load and --resume
        if prefix + "linear.0.weight" in state_dict:

            def take(name: str) -> torch.Tensor:
                return torch.stack([state_dict.pop(prefix + name.format(e)) for e in range(self.members)])

            state_dict[prefix + "skip_weight"] = take("linear.{}.weight")
            state_dict[prefix + "skip_bias"] = take("linear.{}.bias").unsqueeze(1)
            for k in range(len(self.weights)):
                state_dict[prefix + f"weights.{k}"] = take(f"nets.{{}}.{2 * k}.weight")
                state_dict[prefix + f"biases.{k}"] = take(f"nets.{{}}.{2 * k}.bias").unsqueeze(1)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def members_delta(self, x, u, w) -> torch.Tensor:
        """Scaled state change predicted by every member: (B, .) inputs, or (E, B, .) with one batch per member,
        -> (E, B, n)."""
        return self.members_delta_scaled(torch.cat([x, u, w], -1).to(self.in_scale.dtype) / self.in_scale)

    def members_delta_scaled(self, z: torch.Tensor) -> torch.Tensor:
        """Members' outputs on scaled inputs z (B, d) or (E, B, d) -> (E, B, n)."""
        if z.dim() == 2:
            z = z.expand(self.members, *z.shape)
        out = torch.baddbmm(self.skip_bias, z, self.skip_weight.transpose(1, 2))
        h = z
        last = len(self.weights) - 1
        for k, (W, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            h = torch.baddbmm(b, h, W.transpose(1, 2))
            if k < last:
                h = self.activation(h)
        return out + h

    def forward(self, x, u, w):
        """x: (B, n), u: (B, m), w: (B, k) -> x_next: (B, n)."""
        return x + (self.members_delta(x, u, w).mean(0) * self.dx_scale).to(x.dtype)

    def mean_model(self, dtype: torch.dtype | None = None) -> EnsembleMean:
        """This ensemble's mean prediction, as it is now, as one wide MLP (EnsembleMean) in ``dtype`` (default:
        the ensemble's)."""
        return EnsembleMean(self, self.skip_weight.dtype if dtype is None else dtype)


class EnsembleMean(nn.Module):
    """A fixed DynamicsEnsemble's mean prediction as one wide MLP: the members side by side (their first layers
    stacked, deeper ones block-diagonal, the output layer averaging them), the scalings folded into the weights.
    The same function as ``DynamicsEnsemble.forward`` up to rounding, in one matrix product per layer instead
    of E batched ones and a mean (the refinement's rollouts at batch 1, overhead-bound, ran 1.4 times faster).
    A snapshot: its weights are plain tensors that take no gradient and do not follow the ensemble's later fits.
    x: (B, n), u: (B, m), w: (B, k) -> x_next: (B, n)."""

    def __init__(self, ens: DynamicsEnsemble, dtype: torch.dtype):
        super().__init__()
        E = ens.members
        inv = 1.0 / ens.in_scale.double()  # z = (x, u, w) / in_scale, folded into the first layers' columns
        dx = ens.dx_scale.double()  # the change's scale, folded into the output rows
        Ws = [W.detach().double() for W in ens.weights]
        bs = [b.detach().double().squeeze(1) for b in ens.biases]  # (E, out)
        if len(Ws) > 1:
            hidden = [torch.cat(list(Ws[0]), 0) * inv]  # (E * h_1, d)
            hidden += [torch.block_diag(*W) for W in Ws[1:-1]]  # (E * h_k, E * h_{k-1})
            out = torch.cat(list(Ws[-1]), 1) / E  # mean_e W_L^e h^e, (n, E h_L)
        else:  # no hidden layer: the output layer is linear in z, like the skip
            hidden, out = [], Ws[0].mean(0) * inv
        self.hidden_biases = [b.reshape(-1).to(dtype) for b in bs[:-1]]
        self.hidden_weights = [W.to(dtype) for W in hidden]
        self.out_weight = (out * dx[:, None]).to(dtype)
        self.skip_weight = (ens.skip_weight.detach().double().mean(0) * inv * dx[:, None]).to(dtype)  # (n, d)
        skip_b = ens.skip_bias.detach().double().squeeze(1).mean(0)
        self.out_bias = ((skip_b + bs[-1].mean(0)) * dx).to(dtype)  # (n,)
        self.activation = ens.activation
        self.dtype = dtype

    def forward(self, x, u, w):
        z = torch.cat([x, u, w], -1).to(self.dtype)
        h = z
        for W, b in zip(self.hidden_weights, self.hidden_biases, strict=True):
            h = self.activation(torch.addmm(b, h, W.T))
        delta = torch.addmm(torch.addmm(self.out_bias, z, self.skip_weight.T), h, self.out_weight.T)
        return x + delta.to(x.dtype)


def flat_params(module: nn.Module) -> torch.Tensor:
    """All parameters of a module as one flat vector (a copy)."""
    return torch.cat([p.detach().reshape(-1) for p in module.parameters()])


def set_flat_params(module: nn.Module, flat: torch.Tensor) -> None:
    """Write a flat vector back into the module's parameters."""
    i = 0
    with torch.no_grad():
        for p in module.parameters():
            n = p.numel()
            p.copy_(flat[i : i + n].view_as(p))
            i += n
