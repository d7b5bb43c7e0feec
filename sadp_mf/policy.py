"""The policy as deployed: the actor's weights in a safetensors file, evaluated with numpy only (no torch).

``load_policy(DIR)`` returns a callable mapping a float array (B, 2) of [psi, r] to a float array (B, 1) of
rudder angles in rad; anything else (another shape, NaN or Inf, None, text, complex) is a ValueError. Files
are read with ``safetensors`` (no unpickling); a tampered or truncated file is refused with a clear error.
"""

from __future__ import annotations

import json
import threading
from math import isfinite
from pathlib import Path

import numpy as np
from safetensors import safe_open
from safetensors.numpy import save_file

from sadp_mf.atomic import atomic_write
from sadp_mf.errors import UserError


def _relu(z: np.ndarray, out: np.ndarray) -> np.ndarray:
    return np.maximum(z, 0.0, out=out)


def _tanh(z: np.ndarray, out: np.ndarray) -> np.ndarray:
    return np.tanh(z, out=out)


def _elu(z: np.ndarray, out: np.ndarray) -> np.ndarray:
    np.copyto(out, np.where(z > 0, z, np.expm1(np.minimum(z, 0.0))))
    return out


def _softplus(z: np.ndarray, out: np.ndarray) -> np.ndarray:
    return np.logaddexp(z, 0.0, out=out)


_F64 = np.dtype(np.float64)
_ACTS = {"relu": _relu, "tanh": _tanh, "elu": _elu, "softplus": _softplus}  # hidden activations, into ``out``
POLICY_FILE = "policy.safetensors"
SADP_POLICY_FILE = "policy_sadp.safetensors"  # with refine.steps > 0: SADP's own policy, before the refinement
DISTURBANCE_FILE = "disturbance.safetensors"


class DeployedPolicy:
    """u = bound * tanh(W_L act(... act(W_1 (x / scale) + b_1)) + b_L), with numpy.

    The centring of the actor (u(0) = 0) is folded into the last bias at export, the input scaling into the first
    layer at load. A call at batch 1 (a control step) takes a path of two numpy calls per hidden layer: each
    layer's bias is a last row of its weights against a constant 1 at the end of the layer's input, in buffers
    kept per thread (the callable is safe to share between threads), so that nothing is allocated but the output
    (median 8.1 against 12.3 us per call for a 2-64-64-1 actor, 5.9 against 8.4 us for a 2-16-1, side by side on
    this machine in a slow sitting, 2026-12-17). Both paths give the same actions to rounding (test).
    """

    def __init__(
        self,
        layers: list[tuple[np.ndarray, np.ndarray]],
        activation: str,
        scale: np.ndarray,
        bound: np.ndarray,
        kind: str = "actor",
    ):
        if activation not in _ACTS:
            raise UserError(f"policy: unknown activation {activation!r}")
        # per layer, the pre-transposed weights with the bias as a last row, (in + 1, out), contiguous; the input
        # scaling folded into the first layer. The batch path reads them as views (W', b)
        W1, b1 = layers[0]
        layers = [((W1 / scale).T, b1), *((W.T, b) for W, b in layers[1:])]
        self._augmented = [np.ascontiguousarray(np.vstack([Wt, b[None]])) for Wt, b in layers]
        self._layers = [(A[:-1], A[-1]) for A in self._augmented]
        self._act = _ACTS[activation]
        self._relu = activation == "relu"  # the batch-1 path calls np.maximum itself: 0.3 us of 8.3 (measured)
        self._n = self._layers[0][0].shape[0]
        self._one_shape, self._flat_shape = (1, self._n), (self._n,)
        self._local = threading.local()  # the batch-1 path's buffers, one set per thread
        self.bound = bound.copy()
        self.activation = activation
        self.kind = kind  # "actor" (the controller) or "disturbance", as the file says

    @property
    def layers(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """The weights as evaluated, per layer (W' (in, out), b (out,)), the input scaling folded into the first
        layer's W' and the centring into the last b; read-only views (``sadp_mf.export`` writes them out)."""
        views = []
        for Wt, b in self._layers:
            Wt, b = Wt.view(), b.view()
            Wt.flags.writeable = b.flags.writeable = False
            views.append((Wt, b))
        return views

    def __getstate__(self) -> dict:  # copies and pickles leave the per-thread buffers behind
        state = self.__dict__.copy()
        del state["_local"]
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._local = threading.local()

    def _plan(self) -> tuple:
        """A thread's batch-1 buffers: each layer's input with a constant 1 at its end, (1, in + 1); per hidden
        layer (its input, augmented weights, output before the activation, the next input's view it writes)."""
        ins = [np.ones((1, A.shape[0])) for A in self._augmented]
        layers = zip(self._augmented[:-1], ins[:-1], ins[1:], strict=True)
        hidden = [(h, A, np.empty((1, A.shape[1])), nxt[:, :-1]) for A, h, nxt in layers]
        return ins[0][:, :-1], hidden, ins[-1], self._augmented[-1]

    def __call__(self, x) -> np.ndarray:
        """x: (B, n) or (n,) real finite numbers -> u: (B, m).

        Raises:
            ValueError: x is not an array of real numbers (None, text, complex, bool, object), has another shape,
                or holds NaN or Inf; the message names x, its shape or dtype and what is allowed. The checks of a
                float64 (1, n) or (n,) ndarray cost about 0.4 us of the call's ~8 (a type, a shape and two
                math.isfinite); other inputs take a slower path through np.asarray.
        """
        z = x if type(x) is np.ndarray and x.dtype is _F64 else self._coerce(x)
        if z.shape == self._one_shape or z.shape == self._flat_shape:  # a control step
            if self._n == 2 and isfinite(z.item(0)) and isfinite(z.item(1)):
                return self._one(z)
            self._check_finite(z.reshape(1, -1))
            return self._one(z)
        if z.ndim != 2 or z.shape[1] != self._n:
            raise ValueError(
                f"policy: x has shape {z.shape}; expected (B, {self._n}) or ({self._n},) (rows of [psi, r])"
            )
        self._check_finite(z)
        last = len(self._layers) - 1
        for k, (Wt, b) in enumerate(self._layers):
            z = z @ Wt
            z += b
            if k < last:
                self._act(z, z)
        np.tanh(z, out=z)
        z *= self.bound
        return z

    def _coerce(self, x) -> np.ndarray:
        """Anything but a float64 ndarray: converted if it is an array of real numbers, refused otherwise."""
        if x is None or isinstance(x, str | bytes):
            raise ValueError(
                f"policy: x is {type(x).__name__}; expected an array of real numbers of shape (B, {self._n}) "
                f"or ({self._n},)"
            )
        try:
            a = np.asarray(x)
        except Exception as e:  # ragged nested lists, objects numpy cannot read
            raise ValueError(f"policy: x ({type(x).__name__}) is not an array of numbers ({str(e)[:120]})") from None
        if a.dtype.kind not in "fiu":  # not bool, complex, object or text
            raise ValueError(
                f"policy: x has dtype {a.dtype} (shape {a.shape}); expected real numbers (float or int) of shape "
                f"(B, {self._n}) or ({self._n},)"
            )
        return a.astype(np.float64, copy=False)

    @staticmethod
    def _check_finite(z: np.ndarray) -> None:
        ok = np.isfinite(z).all(axis=-1)
        if not ok.all():
            row = int(np.argmin(ok))
            raise ValueError(f"policy: x row {row} is {z[row].tolist()}; states must be finite numbers (no NaN or Inf)")

    def _one(self, z: np.ndarray) -> np.ndarray:
        """The batch-1 path: z (1, n) -> u (1, m), a new array."""
        try:
            first, hidden, last_in, last_weights = self._local.plan
        except AttributeError:
            first, hidden, last_in, last_weights = self._local.plan = self._plan()
        first[...] = z
        relu = self._relu
        for h, A, o, nxt in hidden:
            np.dot(h, A, out=o)
            if relu:
                np.maximum(o, 0.0, out=nxt)
            else:
                self._act(o, nxt)
        u = np.dot(last_in, last_weights)
        np.tanh(u, out=u)
        u *= self.bound
        return u


def _odd_layers(linears) -> list[tuple[np.ndarray, np.ndarray]]:
    """(W, b) per layer of one MLP computing (net(z) - net(-z)) / 2: the net and its mirror side by side (first
    layers stacked [W; -W], deeper ones block-diagonal, the output [W, -W] / 2 without bias, which cancels)."""
    Ws = [lin.weight.detach().double().numpy() for lin in linears]
    bs = [lin.bias.detach().double().numpy() for lin in linears]
    if len(Ws) == 1:  # no hidden layer: net is affine, its odd part linear
        return [(Ws[0].copy(), np.zeros_like(bs[0]))]
    out = [(np.concatenate([Ws[0], -Ws[0]]), np.concatenate([bs[0], bs[0]]))]
    for W, b in zip(Ws[1:-1], bs[1:-1], strict=True):
        zero = np.zeros_like(W)
        out.append((np.block([[W, zero], [zero, W]]), np.concatenate([b, b])))
    out.append((0.5 * np.concatenate([Ws[-1], -Ws[-1]], 1), np.zeros_like(bs[-1])))
    return out


def export_module(module, kind: str) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """Tensors and metadata of an Actor/Disturbance module (torch), with the centring (or, for an odd actor, the
    mirror image) folded in: the deployed policy is one plain MLP either way."""
    import torch  # a module's export only: loading and evaluating a policy is numpy alone (no torch loaded)

    linears = [m for m in module.net if isinstance(m, torch.nn.Linear)]
    tensors: dict[str, np.ndarray] = {}
    if getattr(module, "odd", False):
        for k, (W, b) in enumerate(_odd_layers(linears)):
            tensors[f"W{k}"], tensors[f"b{k}"] = W, b
        linears = None
    with torch.no_grad():
        offset = module.net(torch.zeros(1, module.scale.numel(), dtype=module.scale.dtype))[0]
        if not getattr(module, "centred", False):
            offset = torch.zeros_like(offset)
        for k, lin in enumerate(linears or []):
            tensors[f"W{k}"] = lin.weight.double().numpy().copy()
            b = lin.bias.double()
            tensors[f"b{k}"] = (b - offset.double() if k == len(linears) - 1 else b).numpy().copy()
        tensors["scale"] = module.scale.double().numpy().copy()
        tensors["bound"] = module.bound.double().numpy().copy()
    n_layers = sum(isinstance(m, torch.nn.Linear) for m in module.net)
    act = (
        next(type(m).__name__.lower() for m in module.net if not isinstance(m, torch.nn.Linear))
        if n_layers > 1
        else "tanh"
    )
    meta = {"kind": kind, "activation": act, "layers": str(n_layers), "format": "sadp-mf-policy-1"}
    return tensors, meta


def save_module(module, path: Path, kind: str) -> None:
    """Write an exported actor/disturbance atomically."""
    tensors, meta = export_module(module, kind)
    atomic_write(path, lambda tmp: save_file(tensors, tmp, metadata=meta))


def load_file_policy(path: str | Path) -> DeployedPolicy:
    """Read one exported network."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: policy file not found")
    try:
        with safe_open(str(path), framework="numpy") as f:
            meta = f.metadata() or {}
            keys = set(f.keys())
            n = int(meta.get("layers", "0"))
            need = {f"W{k}" for k in range(n)} | {f"b{k}" for k in range(n)} | {"scale", "bound"}
            if meta.get("format") != "sadp-mf-policy-1" or n < 1 or not need <= keys:
                raise UserError(f"{path}: not a sadp-mf policy file (format {meta.get('format')!r})")
            t = {k: f.get_tensor(k) for k in need}
    except UserError:
        raise
    except Exception as e:  # safetensors raises its own error types for corrupt headers or data
        raise UserError(
            f"{path}: unreadable policy file ({str(e).splitlines()[0] if str(e) else type(e).__name__})"
        ) from None
    layers = [(t[f"W{k}"], t[f"b{k}"]) for k in range(n)]
    for k in range(n):
        W, b = layers[k]
        d_in = t["scale"].size if k == 0 else layers[k - 1][0].shape[0]
        if W.ndim != 2 or b.shape != (W.shape[0],) or W.shape[1] != d_in:
            raise UserError(f"{path}: inconsistent layer shapes at layer {k}")
    if layers[-1][0].shape[0] != t["bound"].size or not all(np.isfinite(a).all() for a in t.values()):
        raise UserError(f"{path}: output size or values are invalid")
    return DeployedPolicy(layers, meta.get("activation", "relu"), t["scale"], t["bound"], meta.get("kind", "actor"))


def load_policy(directory: str | Path) -> DeployedPolicy:
    """The deterministic actor of a run directory: (B, 2) [psi, r] -> (B, 1) rudder angle (rad)."""
    directory = Path(directory)
    return load_file_policy(directory / POLICY_FILE if directory.is_dir() else directory)


def load_disturbance(directory: str | Path) -> DeployedPolicy:
    """The learned worst-case disturbance policy of a run directory: (B, 2) -> (B, 1)."""
    return load_file_policy(Path(directory) / DISTURBANCE_FILE)


def read_metrics(directory: str | Path) -> dict:
    path = Path(directory) / "metrics.json"
    if not path.is_file():
        raise UserError(f"{directory}: no metrics.json (not a finished run directory)")
    try:
        metrics = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, ValueError) as e:
        raise UserError(f"{path}: not a metrics file of sadp-mf ({str(e).splitlines()[0][:120]})") from None
    if not isinstance(metrics, dict):
        raise UserError(f"{path}: not a metrics file of sadp-mf (not a JSON object)")
    return metrics
