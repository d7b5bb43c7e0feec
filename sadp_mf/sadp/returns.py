"""The Monte-Carlo-return mode (model-free, ``training.targets: monte_carlo``): on-policy episodes on the plant, kept
in bounded replay buffers, and the critic's and the J_c network's fits to their returns (Algorithm 1, steps 2-5).
Nothing here calls a dynamics model, learned or analytic: every next state is the plant's.

Episodes start where an operator can start the plant: at states drawn uniformly in Omega (where D_M's episodes
start) or at the constraint states (drawn in Omega too, ``training.pool_states: omega``). The plant is reset at an
episode's start only (``run_episodes``).

Value episodes: an exploratory first input (x_0, u_0, w_0), then the policy pair (u_i, w_i) for T - 1 steps. Every
tuple (x_t, u_t, w_t) of an episode is a critic sample, with the lambda-return of eq. (40) as its target:

    G_t = U_t + gamma ((1 - lam) V(x_{t+1}) + lam G_{t+1}),    G_T = V(x_T),                              (R1)

V(x) = V_{i,j-1}(x, u_i(x), w_i(x)), the critic of the previous inner iteration (eq. (44)). With lam = 1 this is
sum_{l=t}^{T-1} gamma^(l-t) U_l + gamma^(T-t) V(x_T): eq. (40) with N_p = T - t, the truncated episode's tail
bootstrapped by the critic. With returns.value_slope_weight each value episode also runs with its first input
moved by SLOPE_STEP (the plant is deterministic under the policy pair): the pair's difference of discounted cost,
plus gamma^T times its tails' difference by V, is the plant's dG_0/du_0, which the critic's action slope matches.

Staleness: the buffers hold the episodes of the last few PI iterations (``returns.capacity``; the oldest are
overwritten first), so an episode's steps after its first may have been run by a policy up to capacity / episodes
iterations old. Every target is recomputed from the stored utilities in every inner PEV iteration, its bootstraps
with the current policy pair: with lam < 1 an old episode's target weighs its own (stale) steps at the geometric
rate lam and the current policy's value beyond them. The J_c targets (finite horizon, no bootstrap) are stale by
the constraint buffer's capacity alone.

Constraint episodes: from constraint states, the first input the policy's (plus noise), then the policy, under
each constraint adversary (the disturbance held at +omega_m and at -omega_m) for N_c steps: J_c of eq. (64) in the
form of constraint.py from h along the episode. With returns.constraint_lam (the sequence head, which predicts
the sequence y = h(x_{t+1}), ..., h(x_{t+N_c}) of which J_c is aggregated), every step t of every stored episode
is a J_c sample (x_t, u_t, w), its target the h-sequence lambda-target

    y_t[0] = h(x_{t+1}),   y_t[l] = lam y_{t+1}[l - 1] + (1 - lam) b_{t+1}[l - 1],   y_T = b_T,                  (R2)

b_{t+1} the network's sequence at (x_{t+1}, u_i(x_{t+1}), w) under the current policy: with lam = 1 the episode's
own h (the tail beyond its end bootstrapped), with lam = 0 one step of the plant and the network's prediction
from there (the finite-horizon Bellman equation of the sequence, exact for a Q-form in (x, u, w) whatever policy
ran the episode). A stored episode's staleness then fades at the rate lam instead of lasting its whole age.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict
from torch import nn
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from sadp_mf.config import ConstraintConfig, PEVConfig, ProblemConfig, ReturnsConfig
from sadp_mf.plants.base import Plant, StateBox
from sadp_mf.problem import Utility
from sadp_mf.sadp.adversary import Blocks, adversaries
from sadp_mf.sadp.constraint import forward_slopes, safe_cost
from sadp_mf.sadp.continuation import Continuation
from sadp_mf.sadp.pev import PEVResult, fit_constraint_cost, inner_loop, minibatches, regress_value_slopes
from sadp_mf.sadp.rollout import Rollouts


@dataclass(frozen=True)
class EpisodeKeys:
    """The keys of a stored episode of T steps (batch size [E] per TensorDict)."""

    x: str = "x"  # (E, T + 1, n): x_0 .. x_T
    u: str = "u"  # (E, T, m)
    w: str = "w"  # (E, T, k)
    U: str = "U"  # (E, T): U(x_t, u_t, w_t), eq. (3)
    iteration: str = "iteration"  # (E,): the PI iteration whose policy ran the episode (0: the initial policy)
    slope: str = "slope"  # (E, m): a constraint episode's dJ_c/du_0 (constraint.slope_weight > 0)
    # returns.value_slope_weight > 0, a value episode's pairs, one per input j moved by step_j:
    cost_slope: str = "cost_slope"  # (E, m): (sum_t gamma^t (U_t^(j) - U_t)) / step_j over the T steps
    x_moved: str = "x_moved"  # (E, m, n): x_T^(j), the moved episode's last state (its tail's bootstrap)
    step: str = "step"  # (E, m): the signed move step_j


# rad: the input move of the slopes' paired episodes. A forward difference errs by step / 2 times J_c's curvature,
# up to (slope difference)^2 / (4 tau) where two steps of the horizon tie for the max (~4000 at tau = 5e-4); the
# float64 plant's rounding over the step is ~1e-9 of the slope
SLOPE_STEP = 1e-6


KEYS = EpisodeKeys()


class EpisodeBuffer:
    """A bounded replay buffer of whole episodes: a TorchRL ``TensorDictReplayBuffer`` over a
    ``LazyTensorStorage`` of ``capacity`` episodes, written round-robin, so that when it is full the oldest
    episodes are overwritten first.

    Examples:
        >>> buf = EpisodeBuffer(3)
        >>> for i in range(4):
        ...     buf.extend(TensorDict({"iteration": torch.tensor([i])}, batch_size=[1]))
        >>> sorted(buf.all()["iteration"].tolist())
        [1, 2, 3]
    """

    def __init__(self, capacity: int):
        self.capacity = capacity
        self.rb = TensorDictReplayBuffer(storage=LazyTensorStorage(capacity), batch_size=1)

    def __len__(self) -> int:
        return len(self.rb)

    def extend(self, episodes: TensorDict) -> None:
        """Append episodes (batch [E]); of more than ``capacity`` at once only the last ``capacity`` are kept."""
        self.rb.extend(episodes[-self.capacity :])

    def all(self) -> TensorDict:
        """Every stored episode (in storage order), batch [len]."""
        return self.rb.storage[: len(self.rb)]

    def state_dict(self) -> dict:
        """Plain tensors and ints (a checkpoint loads with weights_only)."""
        data = {k: v.clone() for k, v in self.all().items()} if len(self) else {}
        return {"data": data, "cursor": int(self.rb._writer._cursor), "len": len(self)}

    def load_state_dict(self, state: dict) -> None:
        self.rb = TensorDictReplayBuffer(storage=LazyTensorStorage(self.capacity), batch_size=1)
        if state["len"]:
            self.rb.extend(TensorDict(state["data"], batch_size=[state["len"]]))
        self.rb._writer._cursor = int(state["cursor"])  # the next episode overwrites the same slot as before


@torch.no_grad()
def run_episodes(
    plant: Plant,
    x0: torch.Tensor,
    u0: torch.Tensor,
    w0: torch.Tensor,
    steps: int,
    *,
    actor: nn.Module,
    disturbance: nn.Module,
    utility: Utility,
) -> TensorDict:
    """B episodes on the plant: reset once at x0, the first input (u0, w0), then u = actor(x), w = disturbance(x)
    in closed loop, ``steps`` transitions each. The plant is never reset mid-episode.

    Args:
        x0, u0, w0: (B, n), (B, m), (B, k).
    Returns:
        TensorDict [B] of KEYS x (B, steps + 1, n), u (B, steps, m), w (B, steps, k), U (B, steps).
    """
    xs, us, ws = [x0], [], []
    plant.reset(x0.numpy())
    x, u, w = x0, u0, w0
    for t in range(steps):
        if t:
            u, w = actor(x), disturbance(x)
        us.append(u)
        ws.append(w)
        x = torch.from_numpy(plant.step(u.numpy(), w.numpy())).to(x0.dtype)
        xs.append(x)
    X, Uu, W = torch.stack(xs, 1), torch.stack(us, 1), torch.stack(ws, 1)
    cost = utility(X[:, :-1], Uu, W)  # eq. (3), (B, steps)
    return TensorDict({KEYS.x: X, KEYS.u: Uu, KEYS.w: W, KEYS.U: cost}, batch_size=[x0.shape[0]])


def lambda_returns(U: torch.Tensor, v_next: torch.Tensor, gamma: float, lam: float) -> torch.Tensor:
    """The lambda-returns (R1) of episodes truncated after T steps.

    Args:
        U: U_0 .. U_{T-1}, (E, T).
        v_next: V(x_1) .. V(x_T), (E, T); the last is the bootstrap of the truncated tail.
    Returns:
        G_0 .. G_{T-1}, (E, T).
    """
    out = torch.empty_like(U)
    G = v_next[:, -1]  # G_T = V(x_T)
    for t in range(U.shape[1] - 1, -1, -1):
        G = U[:, t] + gamma * ((1.0 - lam) * v_next[:, t] + lam * G)  # (R1)
        out[:, t] = G
    return out


def evaluate_on_episodes(
    critic: nn.Module,
    opt: torch.optim.Optimizer,
    episodes: TensorDict,
    *,
    actor: nn.Module,
    disturbance: nn.Module,
    gamma: float,
    lam: float,
    eps: float,
    max_iters: int,
    steps_per_iter: int,
    minibatch: int,
    gen: torch.Generator,
    slope_weight: float = 0.0,
) -> PEVResult:
    """PEV (Algorithm 1, step 5) on stored episodes: until mean |V_{j+1} - V_j| < eps or max_iters inner
    iterations, each recomputing the targets (R1) with the critic V_{i,j-1} at the current policy pair (eq. (44))
    and regressing V_{i,j} on them (eqs. (43), (45)). With slope_weight > 0 and paired episodes (KEYS.cost_slope),
    the critic's action slope at the episodes' starts also matches the pairs' d G_0 / d u_0, each inner iteration
    its tail bootstrapped by V_{i,j-1}: cost_slope_j + gamma^T (V(x_T^(j)) - V(x_T)) / step_j
    (``pev.regress_value_slopes``)."""
    E, T = episodes[KEYS.U].shape
    x = episodes[KEYS.x]
    n = x.shape[-1]
    with torch.no_grad():  # the samples' features and the bootstraps' inputs are fixed over the inner loop
        feats = critic.features(
            x[:, :-1].reshape(E * T, n), episodes[KEYS.u].reshape(E * T, -1), episodes[KEYS.w].reshape(E * T, -1)
        )
        xn = x[:, 1:].reshape(E * T, n)
        next_feats = critic.features(xn, actor(xn), disturbance(xn))
        v_prev = critic.head(feats)

    def target() -> torch.Tensor:
        v_next = critic.head(next_feats).reshape(E, T)  # V_{i,j-1}(x_{t+1}, u_i, w_i)
        return lambda_returns(episodes[KEYS.U], v_next, gamma, lam).reshape(E * T)  # eqs. (40), (44)

    if not (slope_weight and KEYS.cost_slope in episodes.keys()):
        return inner_loop(critic, opt, feats, v_prev, target, eps, max_iters, steps_per_iter, minibatch, gen)
    step, m = episodes[KEYS.step], episodes[KEYS.step].shape[-1]
    with torch.no_grad():
        xm = episodes[KEYS.x_moved].reshape(E * m, n)
        moved_feats = critic.features(xm, actor(xm), disturbance(xm))
        end_feats = next_feats.reshape(E, T, -1)[:, -1]  # x_T's
    starts = (x[:, 0], episodes[KEYS.u][:, 0], episodes[KEYS.w][:, 0])

    def regress(y: torch.Tensor, batches: torch.Tensor) -> float:
        with torch.no_grad():  # the pairs' tails by V_{i,j-1}
            tail = critic.head(moved_feats).reshape(E, m) - critic.head(end_feats).unsqueeze(-1)
            slopes = episodes[KEYS.cost_slope] + gamma**T * tail.to(step.dtype) / step
        start_batches = minibatches(E, batches.shape[0], min(minibatch // 4, E), gen)
        return regress_value_slopes(critic, opt, feats, y, batches, starts, slopes, slope_weight, start_batches)

    return inner_loop(critic, opt, feats, v_prev, target, eps, max_iters, steps_per_iter, minibatch, gen, regress)


def constraint_windows(episodes: TensorDict, box: StateBox, n_c: int) -> Rollouts:
    """The J_c training tuples of constraint episodes of T >= N_c steps: (x_t, u_t, w_t) with h(x_t) and
    h(x_{t+1}) .. h(x_{t+N_c}) for t = 0 .. T - N_c (every window that lies inside its episode), window-major.
    Returns the tuples as Rollouts (ret, x_boot and visited unused)."""
    x, u, w = episodes[KEYS.x], episodes[KEYS.u], episodes[KEYS.w]
    T = u.shape[1]
    if T < n_c:
        raise ValueError(f"constraint episodes of {T} steps are shorter than N_c = {n_c}")
    h = box.h(x)  # (E, T + 1)
    ts = range(T - n_c + 1)
    cat = torch.cat
    return Rollouts(
        x0=cat([x[:, t] for t in ts]),
        u0=cat([u[:, t] for t in ts]),
        w0=cat([w[:, t] for t in ts]),
        ret=torch.zeros(0, dtype=x.dtype),
        x_boot=None,
        h0=cat([h[:, t] for t in ts]),
        h_seq=cat([h[:, t + 1 : t + 1 + n_c] for t in ts]),
        visited=x[:, :0].reshape(0, x.shape[-1]),
    )


def sequence_lambda_targets(h: torch.Tensor, boot: torch.Tensor, lam: float) -> torch.Tensor:
    """The h-sequence lambda-targets (R2) of every step of episodes of T steps.

    Args:
        h: h(x_1) .. h(x_T), (E, T).
        boot: b_1 .. b_T, the network's sequences at the successors x_{t+1} under the current policy, (E, T, N).
    Returns:
        y_0 .. y_{T-1}, (E, T, N).
    """
    out = torch.empty_like(boot)
    y = boot[:, -1]  # y_T = b_T
    for t in range(h.shape[1] - 1, -1, -1):
        y = torch.cat([h[:, t : t + 1], lam * y[:, :-1] + (1.0 - lam) * boot[:, t, :-1]], -1)  # (R2)
        out[:, t] = y
    return out


@torch.no_grad()
def bootstrapped_steps(episodes: TensorDict, box: StateBox, net: nn.Module, actor: nn.Module, lam: float) -> Rollouts:
    """Every step of constraint episodes of T steps as a J_c sample with its lambda-target (R2), step-major (the E
    episodes' starts first, then their steps 1, ...); the bootstraps by the sequence head ``net`` under ``actor``
    with the episode's held w. Returns Rollouts of E * T rows (h_seq the targets; ret, x_boot, visited unused)."""
    x, u, w = episodes[KEYS.x], episodes[KEYS.u], episodes[KEYS.w]
    E, T, n = u.shape[0], u.shape[1], x.shape[-1]
    xn = x[:, 1:].reshape(E * T, n)
    boot = net.head(net.features(xn, actor(xn), w.reshape(E * T, -1))).to(x.dtype).reshape(E, T, -1)
    h = box.h(x)  # (E, T + 1)
    y = sequence_lambda_targets(h[:, 1:], boot, lam)

    def steps(a: torch.Tensor) -> torch.Tensor:  # (E, T, ...) -> (T * E, ...), step-major
        return a.transpose(0, 1).reshape(E * T, *a.shape[2:])

    return Rollouts(
        x0=steps(x[:, :-1]), u0=steps(u), w0=steps(w), ret=torch.zeros(0, dtype=x.dtype), x_boot=None,
        h0=steps(h[:, :-1]), h_seq=steps(y), visited=x[:, :0].reshape(0, n),
    )  # fmt: skip


class MonteCarloReturns:
    """The mode's data: the plant, the two episode buffers, and the fits on them.

    Args:
        settings: ``returns``: the buffers' capacities, episodes per iteration, their length, lambda.
        plant: the plant (a ``PlantMeter`` in a run, so that every transition is counted).
        utility, box: eq. (3) and the state box.
        constraint: ``constraint``: the adversary, N_c, action noise, J_c's gamma_c, temperature and tolerance,
            the fit's minibatch and expectile.
        pev: ``pev``: the value episodes' action noise, the inner loop's eps, iterations, steps and minibatch.
        problem: ``problem``: Omega of the value episodes' starts, gamma.
        u_bound, w_bound: (m,), (k,).
        gen: the learner's generator (every random number of the mode).
    """

    def __init__(
        self,
        settings: ReturnsConfig,
        plant: Plant,
        utility: Utility,
        box: StateBox,
        *,
        constraint: ConstraintConfig,
        pev: PEVConfig,
        problem: ProblemConfig,
        u_bound: torch.Tensor,
        w_bound: torch.Tensor,
        gen: torch.Generator,
    ):
        self.settings, self.plant, self.utility, self.box = settings, plant, utility, box
        self.constraint_cfg, self.pev_cfg, self.problem_cfg = constraint, pev, problem
        self.u_bound, self.w_bound, self.gen = u_bound, w_bound, gen
        self.values = EpisodeBuffer(settings.capacity)
        self.constraints = EpisodeBuffer(settings.constraint_capacity)
        self.continuation: Continuation | None = None  # returns.continuation_steps: the constraint states' paths

    def _moves(self, u0: torch.Tensor) -> list[torch.Tensor]:
        """The paired episodes' input moves, one per input j: +SLOPE_STEP in input j, -SLOPE_STEP where that would
        leave the bound. m of (B, m)."""
        sign = torch.where(u0 + SLOPE_STEP > self.u_bound, -1.0, 1.0).to(u0.dtype)
        return [SLOPE_STEP * sign * torch.eye(u0.shape[1], dtype=u0.dtype)[j] for j in range(u0.shape[1])]

    def _uniform(self, n: int, bound: torch.Tensor) -> torch.Tensor:
        return (2 * torch.rand((n, bound.numel()), generator=self.gen, dtype=bound.dtype) - 1) * bound

    def starts(self, n: int) -> torch.Tensor:
        """n states uniform in Omega (D_M's episode starts). (n, state_dim)."""
        p = self.problem_cfg
        lo, hi = (torch.tensor(b, dtype=self.u_bound.dtype) for b in (p.omega_low, p.omega_high))
        return lo + (hi - lo) * torch.rand((n, lo.numel()), generator=self.gen, dtype=lo.dtype)

    @torch.no_grad()
    def value_starts(self, actor: nn.Module, disturbance: nn.Module) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The returns.episodes value episodes' starts and first inputs (x0, u0, w0), (E, n), (E, m), (E, k): half
        the policy's input plus N(0, pev.action_noise) (clipped to the bound) with w_i, half uniform in the input
        and disturbance bounds. Every random number of ``value_episodes`` is drawn here."""
        E = self.settings.episodes
        x0 = self.starts(E)
        half = E // 2
        u_pol = actor(x0[:half])
        u_pol = u_pol + self.pev_cfg.action_noise * torch.randn(u_pol.shape, generator=self.gen, dtype=u_pol.dtype)
        u0 = torch.cat(
            [torch.maximum(torch.minimum(u_pol, self.u_bound), -self.u_bound), self._uniform(E - half, self.u_bound)]
        )
        w0 = torch.cat([disturbance(x0[:half]), self._uniform(E - half, self.w_bound)])
        return x0, u0, w0

    @torch.no_grad()
    def value_episodes(
        self, actor: nn.Module, disturbance: nn.Module, iteration: int, starts: tuple[torch.Tensor, ...] | None = None
    ) -> TensorDict:
        """returns.episodes new value episodes under (u_i, w_i) from ``starts`` (``value_starts``'; None: drawn
        now), appended to the buffer; returns them."""
        r, E = self.settings, self.settings.episodes
        x0, u0, w0 = self.value_starts(actor, disturbance) if starts is None else starts
        moves = self._moves(u0) if r.value_slope_weight else []
        ep = run_episodes(
            self.plant, x0.repeat(1 + len(moves), 1), torch.cat([u0, *(u0 + d for d in moves)]),
            w0.repeat(1 + len(moves), 1), r.episode_steps, actor=actor, disturbance=disturbance, utility=self.utility,
        )  # fmt: skip
        if moves:  # the pairs (one batch): their discounted cost differences and last states
            disc = self.problem_cfg.gamma ** torch.arange(r.episode_steps, dtype=u0.dtype)
            G = (ep[KEYS.U] * disc).sum(-1).reshape(1 + len(moves), E)
            step = torch.stack([d.sum(-1) for d in moves], -1)  # (E, m)
            xT = ep[KEYS.x][:, -1].reshape(1 + len(moves), E, -1)
            ep = ep[:E]
            ep[KEYS.cost_slope] = (G[1:] - G[:1]).T / step
            ep[KEYS.x_moved], ep[KEYS.step] = xT[1:].transpose(0, 1), step
        ep[KEYS.iteration] = torch.full((E,), iteration, dtype=torch.int64)
        self.values.extend(ep)
        return ep

    @torch.no_grad()
    def constraint_episodes(
        self, x0: torch.Tensor, actor: nn.Module, disturbance: nn.Module, iteration: int, *, noise: bool
    ) -> tuple[TensorDict, torch.Tensor]:
        """N_c-step episodes from x0 (N, n) under each constraint adversary (one batch), the first input the
        policy's (plus N(0, constraint.action_noise) with ``noise``), appended to the constraint buffer
        state-major (a state's episodes side by side, so that a partial overwrite keeps both). With
        constraint.slope_weight > 0 every episode also runs with each input j moved by SLOPE_STEP (inwards at
        the bound), the rest of it the same: under a held adversary the plant is deterministic, so the pair's
        difference is the plant's dJ_c/du_0, stored as KEYS.slope (only the unmoved episodes are stored).
        Returns the episodes (adversary-major, S * N) and J_c at their starts, (S * N,) adversary-major."""
        c, N = self.constraint_cfg, x0.shape[0]
        advs = adversaries(c.adversary, actor, disturbance, self.w_bound)
        xs = x0.repeat(len(advs), 1)  # adversary-major
        u0 = actor(xs)
        if noise:
            u0 = u0 + c.action_noise * torch.randn(u0.shape, generator=self.gen, dtype=u0.dtype)
            u0 = torch.maximum(torch.minimum(u0, self.u_bound), -self.u_bound)
        m = u0.shape[1]
        moves = self._moves(u0) if c.slope_weight else []
        pairs = 1 + len(moves)
        # rows (adversary, pair, state): each adversary's block holds its unmoved rows, then the moved ones
        u_all = torch.stack([u0, *(u0 + d for d in moves)]).reshape(pairs, len(advs), N, m).transpose(0, 1)
        u_all = u_all.reshape(-1, m)
        x_all = x0.repeat(len(advs) * pairs, 1)
        adversary = Blocks(advs, pairs * N) if len(advs) > 1 else advs[0]
        ep = run_episodes(
            self.plant, x_all, u_all, adversary(x_all), c.n_c, actor=actor, disturbance=adversary,
            utility=self.utility,
        )  # fmt: skip
        roll = constraint_windows(ep, self.box, c.n_c)  # T = N_c: one window per episode, at its start
        jc = safe_cost(roll.h0, roll.h_seq, c.gamma_c, c.temperature, c.tolerance).reshape(len(advs), pairs, N)
        step = torch.stack([d.sum(-1) for d in moves], -1) if moves else 1.0  # each input's signed step, (S * N, m)
        jc, slopes, base = forward_slopes(jc, step)
        ep = ep[base]  # the unmoved episodes
        if moves:
            ep[KEYS.slope] = slopes
        ep[KEYS.iteration] = torch.full((xs.shape[0],), iteration, dtype=torch.int64)
        order = torch.arange(xs.shape[0]).reshape(len(advs), N).T.reshape(-1)  # state-major
        self.constraints.extend(ep[order])
        return ep, jc

    def follow(self, episodes: TensorDict, *, index: torch.Tensor | None = None, keep: torch.Tensor | None = None):
        """With returns.continuation_steps: the successors of constraint episodes (``constraint_episodes``'
        adversary-major output) become the paths of (C1): of the constraint states ``index`` (N,), or of the
        pool's episodes those whose start ``keep`` admits (a mask over the pool, (P,)), as all of them."""
        K = self.settings.continuation_steps
        if not K:
            return
        x = episodes[KEYS.x]
        n_states = keep.numel() if index is None else index.numel()
        paths = x[:, 1 : K + 1].reshape(x.shape[0] // n_states, n_states, K, x.shape[-1])  # (S, N, K, n)
        if index is None:
            self.continuation = Continuation(paths if keep is None else paths[:, keep])
        else:
            self.continuation.update(index, paths)

    def evaluate(self, critic, opt, actor, disturbance) -> PEVResult:
        """PEV on every stored value episode (``evaluate_on_episodes``)."""
        p = self.pev_cfg
        return evaluate_on_episodes(
            critic,
            opt,
            self.values.all(),
            actor=actor,
            disturbance=disturbance,
            gamma=self.problem_cfg.gamma,
            lam=self.settings.lam,
            eps=p.eps,
            max_iters=p.max_iters,
            steps_per_iter=p.steps_per_iter,
            minibatch=p.minibatch,
            gen=self.gen,
            slope_weight=self.settings.value_slope_weight,
        )

    def fit_inputs(self, steps: int, episodes: TensorDict | None = None):
        """What ``fit_jc`` regresses without returns.constraint_lam, for a fit here or in the J_c worker: the
        tuples of the stored constraint episodes (or of ``episodes``), their targets (eq. (64)), the minibatches of
        ``steps`` Adam steps (drawn here, from the learner's generator) and the pairs' slopes (or None)."""
        c = self.constraint_cfg
        episodes = self.constraints.all() if episodes is None else episodes
        size = self.pev_cfg.minibatch if c.minibatch is None else c.minibatch
        roll = constraint_windows(episodes, self.box, c.n_c)  # T = N_c: one window per episode
        target = safe_cost(roll.h0, roll.h_seq, c.gamma_c, c.temperature, c.tolerance)  # eq. (64)
        batches = minibatches(target.shape[0], steps, size, self.gen)
        return roll, target, batches, episodes[KEYS.slope] if c.slope_weight else None

    def fit_jc(
        self, net, opt, steps: int, actor: nn.Module, episodes: TensorDict | None = None, rounds: int = 1
    ) -> tuple[float, float]:
        """Fit the J_c network to the CBF aggregates of the stored constraint episodes (or of ``episodes``),
        ``steps`` Adam steps (eqs. (63), (65)). With returns.constraint_lam: on every step of the episodes, the
        targets (R2) recomputed ``rounds`` times under ``actor`` (the steps split between them), each minibatch
        half episode starts (the constraint states), half later steps. Returns (mean abs error after the fit, max
        target)."""
        c, lam = self.constraint_cfg, self.settings.constraint_lam
        episodes = self.constraints.all() if episodes is None else episodes
        if lam is None:
            roll, target, batches, slopes = self.fit_inputs(steps, episodes)
            mae = fit_constraint_cost(
                net, opt, roll, target, batches=batches, expectile=c.expectile, slopes=slopes,
                slope_weight=c.slope_weight,
            )  # fmt: skip
            return mae, float(target.max())
        size = self.pev_cfg.minibatch if c.minibatch is None else c.minibatch
        slopes = episodes[KEYS.slope] if c.slope_weight else None  # the paired episodes' dJ_c/du_0, (E, m)
        E, T = episodes[KEYS.u].shape[:2]
        for r in range(rounds):
            roll = bootstrapped_steps(episodes, self.box, net, actor, lam)  # (R2) under the current network
            target = safe_cost(roll.h0, roll.h_seq, c.gamma_c, c.temperature, c.tolerance)  # eq. (64)
            n = steps // rounds + (r < steps % rounds)
            half = min(size, E * T) // 2
            batches = torch.cat([minibatches(E, n, half, self.gen), E + minibatches(E * (T - 1), n, half, self.gen)], 1)
            mae = fit_constraint_cost(
                net, opt, roll, target, batches=batches, slopes=slopes, slope_weight=c.slope_weight
            )  # the slopes belong to the first E rows, the starts
        return mae, float(target.max())

    def pim_states(self, n: int) -> torch.Tensor:
        """The PIM's states: the stored value episodes' starts inside the box and as many of their later states
        inside the box, at most n in all (a random draw). (<= n, state_dim)."""
        x = self.values.all()[KEYS.x]
        starts = x[:, 0][self.box.h(x[:, 0]) <= 0]
        later = x[:, 1:].reshape(-1, x.shape[-1])
        later = later[self.box.h(later) <= 0]
        k = max(0, min(n - min(starts.shape[0], n // 2), later.shape[0]))
        starts = starts[torch.randperm(starts.shape[0], generator=self.gen)[: n - k]]
        later = later[torch.randperm(later.shape[0], generator=self.gen)[:k]]
        return torch.cat([starts, later])

    def state_dict(self) -> dict:
        paths = None if self.continuation is None else self.continuation.paths
        return {"values": self.values.state_dict(), "constraints": self.constraints.state_dict(), "paths": paths}

    def load_state_dict(self, state: dict) -> None:
        self.values.load_state_dict(state["values"])
        self.constraints.load_state_dict(state["constraints"])
        paths = state.get("paths")  # None: no continuation (or a checkpoint of 2026-12-24 or before)
        self.continuation = None if paths is None else Continuation(paths)
