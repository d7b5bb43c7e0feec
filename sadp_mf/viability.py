"""The robust viability kernel of the state box, computed on a grid with the plant's own one-step map.

The kernel is the set of states from which SOME input sequence with |u| <= u_bar keeps every state constraint
|x_i| <= b_i (the box h(x) <= 0 of eq. (7); soft bounds included, as ``sadp_mf.evaluate.violations`` counts them)
at every step, for EVERY disturbance sequence with |w| <= A. It is the largest set from which any controller can
be safe, so it is where a closed-loop safety check draws its initial states (``sadp-mf verify``).

Method: a discrete robust viability iteration on the MuJoCo plant.

* Structure used: the yaw angle exerts no force in eq. (66) (there is no restoring moment), so the one-step map
  is F(psi, r, u, w) = (psi + f(r, u, w), g(r, u, w)). This is checked numerically on the plant (to 1e-10) before
  it is used; a plant without it is refused. A kernel is then, for every yaw rate r, an interval of yaw angles
  [L(r), U(r)], and psi needs no grid at all.
* Grid: ``grid`` nodes r_j evenly spaced over [-b_r, b_r] (default 1201, spacing 5.8e-4 rad/s), N_u = 21 inputs
  evenly spaced in [-u_bar, u_bar]. Next-state table f, g for every node, input and w in {-A, +A} from the MuJoCo
  plant (``AUVPlant.transition``: 40 semi-implicit Euler substeps of eq. (66) per 0.2 s control period), computed
  once: grid * 21 * 2 transitions.
* Disturbance extremes suffice: each substep r+ = r + dt (k_u u + k_w w - d1 r - d2 r|r|) / I is increasing in
  r and in w (dt (d1 + 2 d2 |r|) / I ~ 2e-3 << 1) and psi+ = psi + dt r+, so F is componentwise increasing in w
  (the plant is cooperative). Every next state for |w| <= A therefore lies in the order interval (rectangle)
  [F(x, u, -A), F(x, u, +A)], which contains the w = 0 next state too, and the iteration requires that whole
  rectangle to be in the kernel: stricter than testing the three points {-A, 0, +A}.
* Iteration: K_0 = the box; K_{k+1} = {x in K_k : exists u with F(x, u, w) in K_k for all |w| <= A}, until
  K_{k+1} = K_k (the sets only shrink, so it stops). Membership of a next-state rectangle psi + [f-, f+] x
  [g-, g+] is conservative: g+- must be in [-b_r, b_r], and psi + [f-, f+] must lie in the interval of EVERY
  r node j with r_j in the covering range [r_floor(g-), r_ceil(g+)] (tolerance 1e-6 of a spacing), i.e. a point
  between two nodes counts as inside only if both neighbouring rows contain it (the cell rule). Per node the
  union over inputs is an interval in practice; the widest connected piece is kept (a subset: conservative).
* ``Kernel.contains`` uses the same cell rule; ``Kernel.sample`` draws uniformly over the kernel (the strip
  between two nodes is chosen by area, then r and psi uniformly in it); ``viable_fraction`` is the kernel's
  exact share of the area of Omega.

Accuracy: the cell rule makes the estimate an inner one, converging linearly in the spacing. For the paper's box
(|psi|, |r| <= 0.348, u_bar = 0.79) the fraction of Omega is 0.7646 (A = 0) and 0.7574 (A = 0.05) at 1201
nodes, against 0.7676 and 0.7607 from the exact braking curves (the box is kept iff full opposite rudder against
the worst disturbance stops psi before the bound); 0.732 / 0.723 at 121 nodes. The rule needs the spacing well
below the change of r per step near r = 0 (~0.017 rad/s at full rudder): at 41 nodes the A = 0.05 kernel
collapses to empty (points that cannot leave their own cell drift out), so use grid >= 121. It is a grid
approximation, not a proof: a state between two viable rows is assumed viable.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from sadp_mf.config import Config, ProblemConfig
from sadp_mf.errors import UserError
from sadp_mf.plants.auv import make_plant
from sadp_mf.plants.auv_model import eq67

INTERP_TOL = 1e-6  # in node spacings: a next r this close to a node counts as on it
BOX_TOL = 1e-9  # absolute slack on the r bound, as in sadp_mf.evaluate
_FORMAT = "sadp-mf-viability-2"
_CHUNK = 50_000  # transitions per batched plant call

Dynamics = Literal["plant", "eq67"]
_SOURCES = {"plant": "MuJoCo plant", "eq67": "eq. (67)"}


@dataclass
class Kernel:
    """A robust viability kernel: for each r node r_j the interval [L_j, U_j] of viable yaw angles psi.

    Between two nodes the viable psi are those in both neighbours' intervals (the cell rule); an empty row has
    L_j > U_j.

    Attributes:
        bounds: (2,) the box half-widths [b_psi, b_r].
        r_nodes: (G,) the r grid, evenly spaced over [-b_r, b_r].
        lower, upper: (G,) L_j and U_j.
        amplitude: disturbance bound A the kernel is robust to.
        input_bound: u_bar.
        n_inputs: inputs tried per node.
        omega_low, omega_high: (2,) the box Omega the viable fraction refers to.
        dynamics: "plant" (MuJoCo next-state table), "eq67" (the paper's model), or "plant+eq67" (``intersect``).
        iterations: iterations of the viability recursion until it stopped changing.
        seconds: time to compute it (table + iterations; from the run that wrote the cache if cached).
        key: SHA-256 of everything the kernel depends on (the cache key).
        cached: loaded from a cache file.
    """

    bounds: np.ndarray
    r_nodes: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    amplitude: float
    input_bound: float
    n_inputs: int
    omega_low: np.ndarray
    omega_high: np.ndarray
    dynamics: str
    iterations: int
    seconds: float
    key: str
    cached: bool = False

    @property
    def grid(self) -> int:
        return int(self.r_nodes.size)

    @property
    def spacing(self) -> float:
        return float(self.r_nodes[1] - self.r_nodes[0])

    def strips(self) -> tuple[np.ndarray, np.ndarray]:
        """Viable psi interval of each strip r_j < r < r_{j+1}: (lo (G-1,), hi (G-1,)), lo > hi if empty."""
        return np.maximum(self.lower[:-1], self.lower[1:]), np.minimum(self.upper[:-1], self.upper[1:])

    def psi_interval(self, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Viable psi interval at yaw rates r (B,) -> (lo (B,), hi (B,)); empty (lo > hi) outside [-b_r, b_r]."""
        r = np.asarray(r, dtype=np.float64).reshape(-1)
        j0, j1 = _cover(r, r, self.bounds[1], self.grid)
        lo = np.maximum(self.lower[j0], self.lower[j1])
        hi = np.minimum(self.upper[j0], self.upper[j1])
        out = np.abs(r) > self.bounds[1] + BOX_TOL
        return np.where(out, np.inf, lo), np.where(out, -np.inf, hi)

    def contains(self, x: np.ndarray) -> np.ndarray:
        """Membership by the cell rule. x: (B, 2) [psi, r] -> (B,) bool."""
        x = np.asarray(x, dtype=np.float64).reshape(-1, 2)
        lo, hi = self.psi_interval(x[:, 1])
        return (x[:, 0] >= lo) & (x[:, 0] <= hi)

    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """n states uniform over the kernel, all passing ``contains``. Returns (n, 2) [psi, r].

        A strip between two r nodes is drawn with probability proportional to its viable area, then r uniformly
        in the strip and psi uniformly in its interval. Raises UserError if the kernel is empty.
        """
        lo, hi = self.strips()
        area = np.clip(hi - lo, 0.0, None)
        if area.sum() <= 0:
            raise UserError(f"the viability kernel for |w| <= {self.amplitude:g} is empty: no state can be kept safe")
        p = area / area.sum()
        out: list[np.ndarray] = []
        have = 0
        while have < n:
            m = n - have
            j = rng.choice(len(p), size=m, p=p)
            r = self.r_nodes[j] + rng.uniform(0.0, 1.0, size=m) * self.spacing
            psi = lo[j] + rng.uniform(0.0, 1.0, size=m) * (hi[j] - lo[j])
            x = np.stack([psi, r], axis=1)
            x = x[self.contains(x)]  # all of them but for rounding at the strip edges
            out.append(x)
            have += len(x)
        return np.concatenate(out)[:n]

    @property
    def viable_fraction(self) -> float:
        """Area of the kernel within Omega / area of Omega (exact for the cell rule)."""
        lo, hi = self.strips()
        ol, oh = np.asarray(self.omega_low, dtype=float), np.asarray(self.omega_high, dtype=float)
        d_psi = np.clip(np.minimum(hi, oh[0]) - np.maximum(lo, ol[0]), 0.0, None)
        d_r = np.clip(np.minimum(self.r_nodes[1:], oh[1]) - np.maximum(self.r_nodes[:-1], ol[1]), 0.0, None)
        return float((d_psi * d_r).sum() / np.prod(oh - ol))

    def intersect(self, other: Kernel) -> Kernel:
        """The states viable for both kernels' dynamics (same box, grid, amplitude and inputs): per r node the
        intersection of the psi intervals, exact for the cell rule (its max and min commute with the nodes')."""
        same = (
            np.array_equal(self.bounds, other.bounds)
            and np.array_equal(self.r_nodes, other.r_nodes)
            and (self.amplitude, self.input_bound) == (other.amplitude, other.input_bound)
            and self.n_inputs == other.n_inputs
            and np.array_equal(self.omega_low, other.omega_low)
            and np.array_equal(self.omega_high, other.omega_high)
        )
        if not same:
            raise ValueError("kernels of different boxes, grids, amplitudes or inputs cannot be intersected")
        return Kernel(
            bounds=self.bounds,
            r_nodes=self.r_nodes,
            lower=np.maximum(self.lower, other.lower),
            upper=np.minimum(self.upper, other.upper),
            amplitude=self.amplitude,
            input_bound=self.input_bound,
            n_inputs=self.n_inputs,
            omega_low=self.omega_low,
            omega_high=self.omega_high,
            dynamics=f"{self.dynamics}+{other.dynamics}",
            iterations=max(self.iterations, other.iterations),
            seconds=self.seconds + other.seconds,
            key=hashlib.sha256(f"{self.key}&{other.key}".encode()).hexdigest(),
            cached=self.cached and other.cached,
        )

    def describe(self) -> str:
        """One line: what the kernel is and how it was computed."""
        parts = self.dynamics.split("+")  # an intersection's sources (``intersect``)
        src = " and ".join(_SOURCES[p] for p in parts) + (" (viable for all)" if len(parts) > 1 else "")
        fixed = (
            f"fixed point after {self.iterations}" if len(parts) == 1 else f"fixed points after <= {self.iterations}"
        )
        nxt = "the rectangle between w = -A and +A" if self.amplitude > 0 else "w = 0"
        return (
            f"robust viability kernel of |psi| <= {self.bounds[0]:g}, |r| <= {self.bounds[1]:g} for "
            f"|w| <= {self.amplitude:.4g} with |u| <= {self.input_bound:g}: {src} one-step map, {self.grid} r nodes "
            f"x {self.n_inputs} inputs, next states {nxt}, psi exact (no force depends on psi), cell rule in r, "
            f"{fixed} iterations; viable fraction of Omega {self.viable_fraction:.4f}"
        )


# ----------------------------------------------------------------------------------------------------------------
# grid helpers


def _cover(g_lo: np.ndarray, g_hi: np.ndarray, b_r: float, grid: int) -> tuple[np.ndarray, np.ndarray]:
    """First and last r node indices whose range covers [g_lo, g_hi] (same shapes), clipped to the grid."""
    h = 2.0 * b_r / (grid - 1)
    j0 = np.floor((g_lo + b_r) / h + INTERP_TOL)
    j1 = np.ceil((g_hi + b_r) / h - INTERP_TOL)
    j0 = np.clip(j0, 0, grid - 1).astype(np.intp)
    j1 = np.clip(np.maximum(j1, j0), 0, grid - 1).astype(np.intp)
    return j0, j1


def _box_bounds(problem: ProblemConfig) -> np.ndarray:
    """(2,) the tightest bound on each state component over all of problem.state_constraints (hard and soft)."""
    n, m = len(problem.Q), len(problem.R)
    if n != 2 or m != 1:
        raise UserError(
            f"the viability kernel is implemented for the AUV's 2 states and 1 input, the config has {n} and {m}"
        )
    b = np.full(2, np.inf)
    for c in problem.state_constraints:
        b[c.index] = min(b[c.index], c.bound)
    if not np.all(np.isfinite(b)):
        missing = [i for i in range(2) if not np.isfinite(b[i])]
        raise UserError(f"the viability kernel needs a bound on every state component; none on index {missing}")
    return b


def _step_fn(cfg: Config, dynamics: Dynamics, threads: int):
    """(transition(x (B, 2), u (B, 1), w (B, 1)) -> (B, 2), digest of the dynamics, close)."""
    if dynamics == "eq67":
        return eq67, "eq67", lambda: None
    plant = make_plant(cfg, threads=threads)

    def step(x: np.ndarray, u: np.ndarray, w: np.ndarray) -> np.ndarray:
        out = np.empty_like(x)
        for s in range(0, len(x), _CHUNK):
            out[s : s + _CHUNK] = plant.transition(x[s : s + _CHUNK], u[s : s + _CHUNK], w[s : s + _CHUNK])
        return out

    return step, plant.xml_digest, plant.close


def psi_invariance_error(step, bounds: np.ndarray, u_bar: float, amplitude: float) -> float:
    """max |F(x, u, w) - (F([0, r], u, w) + [psi, 0])| over 256 random x, u, w (0 when no force depends on psi)."""
    rng = np.random.default_rng(0)
    n = 256
    x = rng.uniform(-bounds, bounds, size=(n, 2))
    u = rng.uniform(-u_bar, u_bar, size=(n, 1))
    w = rng.uniform(-amplitude, amplitude, size=(n, 1))
    x0 = x.copy()
    x0[:, 0] = 0.0
    a, b = step(x, u, w), step(x0, u, w)
    b[:, 0] += x[:, 0]
    return float(np.abs(a - b).max())


def _table(step, r: np.ndarray, inputs: np.ndarray, dists: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One-step offsets f = psi+ - psi and g = r+ from psi = 0, both (G, N_u, N_w)."""
    R, U, W = np.meshgrid(r, inputs, dists, indexing="ij")
    x = np.stack([np.zeros(R.size), R.ravel()], axis=1)
    nxt = step(x, U.reshape(-1, 1), W.reshape(-1, 1)).reshape(*R.shape, 2)
    return nxt[..., 0], nxt[..., 1]


def _widest_union(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Widest connected piece of the union of intervals [lo, hi] along the last axis. (G, N) -> (G,), (G,)."""
    empty = ~(lo <= hi)
    lo = np.where(empty, np.inf, lo)
    hi = np.where(empty, -np.inf, hi)
    order = np.argsort(lo, axis=-1)
    s_lo = np.take_along_axis(lo, order, -1)
    s_hi = np.take_along_axis(hi, order, -1)
    run_hi = np.maximum.accumulate(s_hi, axis=-1)  # right end of the piece so far
    prev = np.concatenate([np.full((lo.shape[0], 1), -np.inf), run_hi[:, :-1]], axis=-1)
    start = s_lo > prev  # a gap before this interval: a new piece starts
    piece_lo = np.maximum.accumulate(np.where(start, s_lo, -np.inf), axis=-1)
    with np.errstate(invalid="ignore"):
        width = np.where(np.isfinite(piece_lo) & np.isfinite(run_hi), run_hi - piece_lo, -np.inf)
    best = np.argmax(width, axis=-1)[:, None]
    L = np.take_along_axis(piece_lo, best, -1)[:, 0]
    U = np.take_along_axis(run_hi, best, -1)[:, 0]
    none = ~np.isfinite(np.take_along_axis(width, best, -1)[:, 0])
    return np.where(none, np.inf, L), np.where(none, -np.inf, U)


def _iterate(
    f: np.ndarray, g: np.ndarray, bounds: np.ndarray, max_iters: int = 100_000
) -> tuple[np.ndarray, np.ndarray, int]:
    """The viability recursion on a next-state table f, g (G, N_u, N_w). Returns (L (G,), U (G,), iterations)."""
    G = f.shape[0]
    b_psi, b_r = bounds
    f_lo, f_hi = f.min(-1), f.max(-1)  # the order interval over |w| <= A (monotone in w)
    g_lo, g_hi = g.min(-1), g.max(-1)
    r_ok = (g_lo >= -b_r - BOX_TOL) & (g_hi <= b_r + BOX_TOL)  # next r inside the box
    j0, j1 = _cover(g_lo, g_hi, b_r, G)
    span = int((j1 - j0).max())
    L, U = np.full(G, -b_psi), np.full(G, b_psi)  # K_0: the box
    for it in range(1, max_iters + 1):
        # the psi every covering row admits, (G, N_u)
        Lc, Uc = L[j0], U[j0]
        for k in range(1, span + 1):
            jj = np.minimum(j0 + k, j1)
            Lc, Uc = np.maximum(Lc, L[jj]), np.minimum(Uc, U[jj])
        # psi + [f-, f+] in [Lc, Uc], and psi in K_k's own row
        lo = np.maximum(Lc - f_lo, L[:, None])
        hi = np.minimum(Uc - f_hi, U[:, None])
        hi = np.where(r_ok, hi, -np.inf)
        newL, newU = _widest_union(lo, hi)  # exists u
        newL, newU = np.maximum(newL, L), np.minimum(newU, U)  # K_{k+1} is a subset of K_k
        if np.array_equal(newL, L) and np.array_equal(newU, U):
            return L, U, it
        L, U = newL, newU
    raise RuntimeError(f"the viability iteration did not reach a fixed point in {max_iters} iterations")


# ----------------------------------------------------------------------------------------------------------------
# the kernel, with a cache


def kernel_key(cfg: Config, amplitude: float, grid: int, n_inputs: int, dynamics: Dynamics, plant_digest: str) -> str:
    """SHA-256 of everything the kernel depends on: plant (xml + overrides), box, u_bar, A, grid, method."""
    payload = {
        "format": _FORMAT,
        "plant": plant_digest,
        "dynamics": dynamics,
        "bounds": _box_bounds(cfg.problem).tolist(),
        "input_bound": float(cfg.problem.input_bound[0]),
        "amplitude": float(amplitude),
        "grid": int(grid),
        "n_inputs": int(n_inputs),
        "interp_tol": INTERP_TOL,
    }
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()


def _load_cached(path: Path, key: str, grid: int) -> dict | None:
    """The cached (lower, upper, meta) if the file is readable and its key matches, else None."""
    try:
        with np.load(path, allow_pickle=False) as f:
            meta = json.loads(str(f["meta"]))
            lower, upper = f["lower"], f["upper"]
    except (OSError, ValueError, KeyError):
        return None
    if meta.get("key") != key or lower.shape != (grid,) or upper.shape != (grid,):
        return None
    return {"lower": lower.astype(np.float64), "upper": upper.astype(np.float64), **meta}


def _save_cached(path: Path, lower: np.ndarray, upper: np.ndarray, meta: dict) -> None:
    """Write atomically (temporary file, then rename); an unwritable cache directory is skipped."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        os.close(fd)
        try:
            with open(tmp, "wb") as f:
                np.savez(f, lower=lower, upper=upper, meta=np.array(json.dumps(meta)))
            os.replace(tmp, path)
        finally:
            Path(tmp).unlink(missing_ok=True)
    except OSError:
        pass


def viable_kernel(
    cfg: Config,
    amplitude: float,
    grid: int = 1201,
    *,
    n_inputs: int = 21,
    dynamics: Dynamics = "plant",
    cache_dir: str | Path | None = None,
    threads: int = 2,
) -> Kernel:
    """The robust viability kernel of the config's state box for |w| <= amplitude (method: module docstring).

    Args:
        cfg: the experiment (plant and overrides, state constraints, input bound, Omega).
        amplitude: disturbance bound A >= 0.
        grid: r nodes (>= 121 recommended; 1201 costs ~3 s on the plant and is within 0.4 % of the exact area).
        n_inputs: inputs tried per node, evenly spaced in [-u_bar, u_bar] (odd keeps u = 0).
        dynamics: "plant" (the MuJoCo plant, default) or "eq67" (the paper's model, for comparison).
        cache_dir: directory for ``viability-<key>.npz`` cache files; None disables the cache.
        threads: threads of the MuJoCo rollout pool.

    Raises:
        UserError: a negative amplitude, a grid below 3, a config the method does not cover, or a plant whose
            one-step map depends on psi.
    """
    if not np.isfinite(amplitude) or amplitude < 0:
        raise UserError(f"disturbance amplitude {amplitude!r}: must be a finite number >= 0")
    if grid < 3 or n_inputs < 2:
        raise UserError(f"viability grid {grid}, inputs {n_inputs}: need grid >= 3 and inputs >= 2")
    bounds = _box_bounds(cfg.problem)
    u_bar = float(cfg.problem.input_bound[0])
    r_nodes = np.linspace(-bounds[1], bounds[1], grid)
    step, digest, close = _step_fn(cfg, dynamics, threads)
    try:
        key = kernel_key(cfg, amplitude, grid, n_inputs, dynamics, digest)
        common = dict(
            bounds=bounds,
            r_nodes=r_nodes,
            amplitude=float(amplitude),
            input_bound=u_bar,
            n_inputs=n_inputs,
            omega_low=np.asarray(cfg.problem.omega_low, dtype=float),
            omega_high=np.asarray(cfg.problem.omega_high, dtype=float),
            dynamics=dynamics,
            key=key,
        )
        path = Path(cache_dir) / f"viability-{key[:16]}.npz" if cache_dir is not None else None
        hit = _load_cached(path, key, grid) if path is not None and path.is_file() else None
        if hit is not None:
            return Kernel(
                lower=hit["lower"],
                upper=hit["upper"],
                iterations=int(hit["iterations"]),
                seconds=float(hit["seconds"]),
                cached=True,
                **common,
            )
        t0 = time.perf_counter()
        err = psi_invariance_error(step, bounds, u_bar, amplitude)
        if err > 1e-10:
            raise UserError(
                f"plant: the one-step map depends on psi (deviation {err:.2e}); the viability kernel method "
                "needs a plant without a yaw restoring moment"
            )
        inputs = np.linspace(-u_bar, u_bar, n_inputs)
        dists = np.array([-amplitude, amplitude]) if amplitude > 0 else np.zeros(1)
        f, g = _table(step, r_nodes, inputs, dists)
    finally:
        close()
    lower, upper, iterations = _iterate(f, g, bounds)
    seconds = time.perf_counter() - t0
    if path is not None:
        _save_cached(path, lower, upper, {"key": key, "iterations": iterations, "seconds": seconds})
    return Kernel(lower=lower, upper=upper, iterations=iterations, seconds=seconds, **common)


def monotonicity_gap(cfg: Config, amplitude: float, n: int = 512, n_w: int = 9, *, threads: int = 2) -> float:
    """Check of the extremes argument on the plant: the largest amount by which a next state F(x, u, w) for
    |w| <= A (n_w values, n random x and u in the box) leaves the rectangle [F(x, u, -A), F(x, u, +A)]
    (0.0 when F is componentwise monotone in w)."""
    step, _, close = _step_fn(cfg, "plant", threads)
    try:
        bounds = _box_bounds(cfg.problem)
        u_bar = float(cfg.problem.input_bound[0])
        rng = np.random.default_rng(1)
        x = rng.uniform(-bounds, bounds, size=(n, 2))
        u = rng.uniform(-u_bar, u_bar, size=(n, 1))
        X = np.stack([step(x, u, np.full((n, 1), w)) for w in np.linspace(-amplitude, amplitude, n_w)])
    finally:
        close()
    lo, hi = X[0], X[-1]
    return float(max((lo - X).max(), (X - hi).max(), 0.0))
