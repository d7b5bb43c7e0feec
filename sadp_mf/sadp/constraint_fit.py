"""The fit of the constraint-cost network J_c(x, u, w) (Algorithm 1, steps 3-4, eqs. (62)-(65)), model-free: its
N_c-step rollout targets under the current policy and the constraint adversaries, and the regression on them.

The fit reads the policy u_i and the learner's source (the learned model), not the critic, so it can run beside
PEV: with ``training.constraint_worker`` a worker process on the second core (``ConstraintFitWorker``) fits while
the learner evaluates the policy. The learner draws every random number of the fit (states, action noise,
minibatches) before it hands it over, so a run is bit for bit the same with the worker as without it.

Why a process of our own and not a library's pool: the job is stateful in a small way (the network's and Adam's
state go out and come back each PI iteration) and must fail loudly; a thread does not help (the fit is many
small torch calls, so the GIL serialises it with PEV: 1.8 s together against 1.1 s in sequence, measured).
"""

from __future__ import annotations

import io
import multiprocessing
import signal
import traceback
import weakref
from dataclasses import dataclass

import torch
from torch import nn

from sadp_mf.config import ConstraintConfig
from sadp_mf.plants.base import StateBox
from sadp_mf.problem import Utility
from sadp_mf.sadp.adversary import adversaries
from sadp_mf.sadp.constraint import forward_slopes, safe_cost
from sadp_mf.sadp.pev import fit_constraint_cost
from sadp_mf.sadp.rollout import Rollouts, concat_rollouts, rollout_targets


@torch.no_grad()
def constraint_targets(
    source,
    x0: torch.Tensor,
    u0: torch.Tensor,
    *,
    actor: nn.Module,
    disturbance: nn.Module,
    w_bound: torch.Tensor,
    utility: Utility,
    box: StateBox,
    constraint: ConstraintConfig,
    gamma: float,
) -> tuple[Rollouts, torch.Tensor]:
    """N_c-step rollouts from (x0, u0, w) under (u_i, w) for each adversary w (``adversary.adversaries``): the J_c
    targets of eq. (64) in the form of constraint.py.

    Args:
        source: the learner's source of next states (sadp/rollout.py).
        x0, u0: the tuples' states and actions, (B, n), (B, m).
        actor, disturbance: the policy pair u_i, w_i (w_i only for ``constraint.adversary: learned``).
        w_bound: omega_m, (k,).
        utility, box: eq. (3) and the state box.
        constraint: ``constraint``: the adversary, N_c, and gamma_c, temperature and tolerance of J_c.
        gamma: the discount of eq. (2) (``problem.gamma``).

    Returns:
        (rollouts, J_c): the S adversaries' tuples stacked, S * B rows (adversary-major), and J_c, (S * B,).
    """
    rolls = []
    for adversary in adversaries(constraint.adversary, actor, disturbance, w_bound):
        rolls.append(
            rollout_targets(
                source,
                x0,
                u0,
                adversary(x0),
                None,
                actor=actor,
                disturbance=adversary,
                utility=utility,
                box=box,
                gamma=gamma,
                n_p=1,
                n_c=constraint.n_c,
                monte_carlo=True,
            )
        )
    roll = concat_rollouts(rolls)
    return roll, safe_cost(roll.h0, roll.h_seq, constraint.gamma_c, constraint.temperature, constraint.tolerance)


def targets_and_slopes(
    source, x0: torch.Tensor, u0: torch.Tensor, *, step: float = 1e-4, **targets
) -> tuple[Rollouts, torch.Tensor, torch.Tensor]:
    """``constraint_targets`` with dJ_c/du_0 by forward differences of the same rollouts: u_0 and u_0 + step in
    each input as one batch of (1 + m) B rows (a third of the time of reverse-mode autograd through the N_c steps
    beside the targets' batch, measured). The difference errs by step / 2 times J_c's curvature in u (largest where
    two steps of the horizon nearly tie for its max: about (slope difference)^2 / (4 tau)) and by the model's
    rounding over the step (a float32 model: about 1e-3 of the slope); an adversary that switches with the input
    (``opposing``) can make it jump. ``targets``: ``constraint_targets``' keyword arguments.

    Returns (rollouts, J_c, slopes) of the B rows at u_0: S * B rows adversary-major, (S * B,), (S * B, m)."""
    B, m = u0.shape
    eye = step * torch.eye(m, dtype=u0.dtype)
    u = torch.cat([u0, *(u0 + eye[j] for j in range(m))])  # ((1 + m) B, m)
    roll, jc = constraint_targets(source, x0.repeat(1 + m, 1), u, **targets)
    jc, slopes, rows = forward_slopes(jc.reshape(-1, 1 + m, B), step)  # adversary, (u_0, input j + step), row
    at_u0 = Rollouts(
        roll.x0[rows], roll.u0[rows], roll.w0[rows], roll.ret[rows], None, roll.h0[rows], roll.h_seq[rows],
        roll.visited[:0],
    )  # fmt: skip
    return at_u0, jc, slopes


@dataclass
class ConstraintFit:
    """What one fit reads and writes: the policy pair, the J_c network and its optimiser (in the learner: its
    own modules; in the worker: copies, loaded from each job). ``constraint`` and ``gamma`` as in
    ``constraint_targets``; ``constraint.expectile`` is the fit's."""

    constraint: ConstraintConfig
    gamma: float
    source: object
    utility: Utility
    box: StateBox
    w_bound: torch.Tensor
    actor: nn.Module
    disturbance: nn.Module
    net: nn.Module
    opt: torch.optim.Optimizer

    def targets(self, x: torch.Tensor, u: torch.Tensor) -> tuple[Rollouts, torch.Tensor]:
        """The J_c targets of (x, u) under the policy (``constraint_targets``)."""
        return constraint_targets(
            self.source,
            x,
            u,
            actor=self.actor,
            disturbance=self.disturbance,
            w_bound=self.w_bound,
            utility=self.utility,
            box=self.box,
            constraint=self.constraint,
            gamma=self.gamma,
        )

    def __call__(self, x: torch.Tensor, u: torch.Tensor, batches: torch.Tensor) -> tuple[float, float]:
        """Fit the network to the J_c targets of (x, u) ((N, n), (N, m)) under the policy, one Adam step per row of
        `batches` ((steps, b) indices into the S * N target rows). Returns (mean abs error after the fit, max
        target)."""
        c, slopes = self.constraint, None
        if c.slope_weight:  # the targets and their action slopes through the learned model
            croll, target, slopes = targets_and_slopes(
                self.source, x, u, actor=self.actor, disturbance=self.disturbance, w_bound=self.w_bound,
                utility=self.utility, box=self.box, constraint=c, gamma=self.gamma,
            )  # fmt: skip
        else:
            croll, target = self.targets(x, u)  # eq. (64)
        mae = fit_constraint_cost(
            self.net,
            self.opt,
            croll,
            target,
            batches=batches,
            expectile=c.expectile,
            slopes=slopes,
            slope_weight=c.slope_weight,
        )  # eqs. (63), (65)
        return mae, float(target.max())

    def job(self, x: torch.Tensor, u: torch.Tensor, batches: torch.Tensor) -> dict:
        """The fit as a message: the inputs and the state it starts from."""
        return {
            "x": x, "u": u, "batches": batches,
            "actor": self.actor.state_dict(), "disturbance": self.disturbance.state_dict(),
            "net": self.net.state_dict(), "opt": self.opt.state_dict(),
        }  # fmt: skip

    def given_job(
        self, roll: Rollouts, target: torch.Tensor, batches: torch.Tensor, slopes: torch.Tensor | None
    ) -> dict:
        """A fit on given targets as a message (the Monte-Carlo-return mode's, of plant episodes: sadp/returns.py):
        ``fit_constraint_cost``'s inputs and the network's state it starts from."""
        return {
            "roll": roll, "target": target, "batches": batches, "slopes": slopes,
            "net": self.net.state_dict(), "opt": self.opt.state_dict(),
        }  # fmt: skip

    def run(self, job: dict) -> dict:
        """Load a job's state, fit, and return the state it ends with (the worker's side)."""
        self.net.load_state_dict(job["net"])
        self.opt.load_state_dict(job["opt"])
        if "roll" in job:  # given targets (``given_job``): no rollouts here
            c = self.constraint
            mae = fit_constraint_cost(
                self.net, self.opt, job["roll"], job["target"], batches=job["batches"], expectile=c.expectile,
                slopes=job["slopes"], slope_weight=c.slope_weight,
            )  # fmt: skip
            target_max = float(job["target"].max())
        else:
            self.actor.load_state_dict(job["actor"])
            self.disturbance.load_state_dict(job["disturbance"])
            mae, target_max = self(job["x"], job["u"], job["batches"])
        return {"net": self.net.state_dict(), "opt": self.opt.state_dict(), "mae": mae, "target_max": target_max}

    def load(self, result: dict) -> tuple[float, float]:
        """Take a fit's result into this side's network and optimiser. Returns (mean abs error, max target)."""
        self.net.load_state_dict(result["net"])
        self.opt.load_state_dict(result["opt"])
        return result["mae"], result["target_max"]


def _dumps(obj) -> bytes:
    """Plain copies of the tensors (torch.save into memory): no storage is shared between the processes."""
    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.getvalue()


def _loads(data: bytes):
    return torch.load(io.BytesIO(data), weights_only=False)  # our own messages between our own processes


def _serve(conn, fit_bytes: bytes, threads: int) -> None:
    """The worker's loop: a job in, its result (or the traceback of its failure) out, until None or EOF."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the learner's to handle; it closes the worker
    torch.set_num_threads(threads)
    fit: ConstraintFit = _loads(fit_bytes)
    while True:
        try:
            data = conn.recv_bytes()
        except EOFError:  # the learner is gone
            return
        job = _loads(data)
        if job is None:
            return
        try:
            conn.send_bytes(_dumps(("ok", fit.run(job))))
        except Exception:
            conn.send_bytes(_dumps(("error", traceback.format_exc())))


class ConstraintFitWorker:
    """A ConstraintFit in a worker process (spawned, so no torch state is inherited): ``submit`` a job, do other
    work, ``result`` waits for it. One job at a time. The worker holds a copy of the fit's static part (config,
    source, learned model) from its start: a learner whose model changes must close it (``SADP.load_state_dict``
    does). Any failure of the exchange (a dead worker, an interrupt while waiting) closes it for good: a later
    call raises instead of reading a stale reply."""

    def __init__(self, fit: ConstraintFit, threads: int):
        ctx = multiprocessing.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_serve, args=(child, _dumps(fit), threads), daemon=True, name="sadp-mf J_c")
        self._proc.start()
        child.close()
        self._pending = False
        self._finalizer = weakref.finalize(self, _shutdown, self._proc, self._conn)  # also if never closed

    @property
    def alive(self) -> bool:
        return self._finalizer.alive and self._proc.is_alive()

    def submit(self, job: dict) -> None:
        if not self.alive:
            raise RuntimeError(f"the J_c worker process is gone (exit code {self._proc.exitcode})")
        if self._pending:
            raise RuntimeError("the J_c worker has a job already")
        try:
            self._conn.send_bytes(_dumps(job))
        except BaseException:
            self.close()
            raise
        self._pending = True

    def result(self) -> dict:
        if not self._pending:
            raise RuntimeError("no J_c fit was submitted")
        try:
            while not self._conn.poll(1.0):  # wait, but notice a worker that died without a word
                if not self._proc.is_alive():
                    raise EOFError
            status, payload = _loads(self._conn.recv_bytes())
        except EOFError:
            self.close()
            raise RuntimeError(f"the J_c worker process died (exit code {self._proc.exitcode})") from None
        except BaseException:  # e.g. Ctrl-C while waiting: the reply would be out of step with the next job
            self.close()
            raise
        self._pending = False
        if status != "ok":
            raise RuntimeError(f"the J_c fit failed in the worker process:\n{payload}")
        return payload

    def close(self) -> None:
        """Stop the worker (it finishes its job first, for at most 5 s). Idempotent."""
        self._pending = False
        self._finalizer()


def _shutdown(proc, conn) -> None:
    if proc.is_alive():
        try:
            conn.send_bytes(_dumps(None))
        except (BrokenPipeError, OSError):
            pass
        proc.join(timeout=5)
        if proc.is_alive():
            proc.terminate()
            proc.join(timeout=5)
    conn.close()
