"""Nonlinear MPC on eq. (67) and the reference optimum of the plant eq. (66), both with CasADi.

* :class:`MPCController`: receding-horizon control with the paper's discrete model eq. (67) as prediction model,
  the discounted utility eq. (3) (disturbance zero in the prediction), hard input and state bounds and an optional
  discounted-LQR terminal cost. The NLP is built once, parameterised by the current state, and warm-started from
  the shifted previous solution; each step solves it with IPOPT to tolerance (``mpc.solver: ipopt``) or takes one
  SQP step of it, the real-time iteration (``mpc.solver: rti``: CasADi's sqpmethod, one iteration, exact Hessian,
  no line search, the sparse active-set QP solver qrqp).
* :func:`reference_optimum`: the true constrained open-loop optimum from x0 on the *plant*, an accurate RK4
  integration of the ODE eq. (66) whose constants are read from the MuJoCo model (so overrides are honoured).

Sign conventions as in the package: costs are minimised, constraints are ``|x_i| <= b_i``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import casadi as ca
import mujoco
import numpy as np

from sadp_mf.config import Config, ProblemConfig
from sadp_mf.lqr import discounted_lqr
from sadp_mf.plants import auv_model
from sadp_mf.plants.auv import control_period, load_model

_OK = ("Solve_Succeeded", "Solved_To_Acceptable_Level")
# sqpmethod's statuses after its single iteration (the step was small enough to count as converged, or not)
_RTI_OK = ("Solve_Succeeded", "Maximum_Iterations_Exceeded")
# a QP step that leaves the variable bounds by more than this is a failed QP: qrqp declares convergence on partial
# steps measured up to 2e-4 outside an active state bound; a failed QP (an infeasible state) left them by 0.45
_RTI_FEAS_TOL = 1e-3
_SOFT_L1 = 1e3  # exact-penalty weight of the slack of the soft fallback (per unit of state-bound violation)
_SOFT_L2 = 1e4  # quadratic part of the slack penalty (keeps the fallback strictly convex in the slacks)


# ----------------------------------------------------------------------------------------------------------------
# shared pieces


def terminal_lqr(problem: ProblemConfig) -> tuple[np.ndarray, np.ndarray]:
    """P (2, 2) and K (1, 2) of the discounted LQR of eq. (67) linearised at the origin, with problem.Q, problem.R
    of eq. (3) and problem.gamma."""
    A, B, _ = auv_model.linearisation()
    return discounted_lqr(A, B, np.diag(problem.Q), np.diag(problem.R), problem.gamma)


@dataclass(frozen=True)
class _Bounds:
    """Hard state bounds (index, bound) and soft penalties (index, bound, weight) of a problem's state constraints."""

    hard: tuple[tuple[int, float], ...]
    soft: tuple[tuple[int, float, float], ...]

    @classmethod
    def of(cls, problem: ProblemConfig, margin: float = 0.0) -> _Bounds:
        """The bounds of problem.state_constraints, the hard ones tightened by ``margin`` (state units)."""
        hard = tuple((c.index, c.bound - margin) for c in problem.state_constraints if c.kind == "hard")
        soft = tuple((c.index, c.bound, c.weight) for c in problem.state_constraints if c.kind == "soft")
        if any(b <= 0 for _, b in hard):
            raise ValueError(f"margin {margin} leaves an empty state box")
        return cls(hard, soft)


def _stage_cost(x: ca.SX, u: ca.SX, q: np.ndarray, r: np.ndarray, bounds: _Bounds) -> ca.SX:
    """U(x, u, 0) = x'Qx + u'Ru (eq. 3, w = 0) plus the penalties of soft state constraints. x: (n,), u: (m,)."""
    U = ca.dot(q, x * x) + ca.dot(r, u * u)  # eq. (3)
    for i, b, weight in bounds.soft:
        U += weight * ca.fmax(ca.fabs(x[i]) / b - 1.0, 0.0) ** 2
    return U


def _eq67(x: ca.SX, u: ca.SX) -> ca.SX:
    """eq. (67) with w = 0, symbolic. x: (2,), u: (1,) -> (2,)."""
    psi, r = x[0], x[1]
    return ca.vertcat(
        psi + auv_model.A_PSI_R * r,  # eq. (67), first row
        auv_model.A_R * r + auv_model.A_RR * r * ca.fabs(r) + auv_model.B_U * u[0],  # eq. (67), second row
    )


def _rti_options() -> dict:
    """sqpmethod as a real-time iteration: one full SQP step (no line search), quiet, never raising."""
    return {
        "max_iter": 1,
        "max_iter_ls": 0,
        "hessian_approximation": "exact",
        "qpsol": "qrqp",  # measured fastest here: 0.42 ms per step at N = 60, qpOASES 7-11 ms, OSQP 0.65-0.98 ms
        "qpsol_options": {"print_iter": False, "print_header": False, "error_on_fail": False},
        "print_header": False,
        "print_iteration": False,
        "print_status": False,
        "print_time": False,
        "record_time": True,  # stats()["t_wall_total"]: the solver's own time, without the call's conversions
        "error_on_fail": False,
    }


def _ipopt_options(max_iter: int, tol: float) -> dict:
    return {
        "ipopt.print_level": 0,
        "ipopt.sb": "yes",
        "print_time": False,
        "record_time": True,  # stats()["t_wall_total"]: the solver's own time, without the call's conversions
        "error_on_fail": False,
        "ipopt.max_iter": max_iter,
        "ipopt.tol": tol,
        "ipopt.acceptable_tol": max(tol, 1e-6),
        "ipopt.acceptable_iter": 5,
    }


# ----------------------------------------------------------------------------------------------------------------
# MPC


class MPCController:
    """Nonlinear MPC with the prediction model eq. (67), the discounted utility eq. (3) and hard bounds.

    At each call, with the measured state as parameter p = x_0, it solves (multiple shooting)

        min  sum_{k<N} gamma^k (x_k'Qx_k + u_k'Ru_k) [+ gamma^N x_N' P x_N]
        s.t. x_{k+1} = f_67(x_k, u_k, 0),  |u_k| <= u_bar,  |x_{k,i}| <= b_i for k = 1..N (hard i)

    and applies u_0. The NLP is built once; successive solves are warm-started from the shifted previous solution
    (primal and dual). ``cfg.mpc.solver`` picks how each step solves it: ``ipopt`` to tolerance, or ``rti``, the
    real-time iteration: one SQP step from the shifted guess (sqpmethod with qrqp), whose QP is accepted if its new
    iterate is finite and inside the variable bounds (to 1e-3). If the hard problem fails (an infeasible state, or
    the solver gives up), a soft-constrained copy with penalised slacks on the state bounds is solved instead (by
    IPOPT, whatever the solver), and the step is counted in ``infeasible_steps``; if that fails too, the best
    available input (the iterate's, or the LQR input) is used. It never raises.

    Args:
        cfg: the experiment config; uses ``cfg.mpc`` and ``cfg.problem``.

    Attributes:
        horizon: N.
        P: (2, 2) terminal weight (zeros if ``terminal_cost == 'none'``); K: (1, 2) the LQR gain.
        infeasible_steps: calls in which the hard-constrained NLP failed and a fallback was used.
        calls: number of calls since construction.
        solver: ``cfg.mpc.solver``.
        last_status: the solver's return status of the last call (prefixed ``soft:`` / ``lqr`` for fallbacks).
        last_iterations: solver iterations of the last call (summed over the fallback, which is always IPOPT).
        last_solver_seconds: wall time inside the solver of the last call's hard NLP (CasADi's ``t_wall_total``:
            without Python's conversions of the arguments and results).
    """

    def __init__(self, cfg: Config):
        if cfg.state_dim != 2 or cfg.action_dim != 1:
            raise ValueError("MPCController predicts with eq. (67): state_dim must be 2 and action_dim 1")
        self.cfg = cfg
        self.horizon = N = cfg.mpc.horizon
        self.gamma = cfg.problem.gamma
        self.u_bar = float(cfg.problem.input_bound[0])
        self._q = np.asarray(cfg.problem.Q, dtype=float)
        self._r = np.asarray(cfg.problem.R, dtype=float)
        self._bounds = _Bounds.of(cfg.problem)
        P, self.K = terminal_lqr(cfg.problem)
        self.P = P if cfg.mpc.terminal_cost == "lqr" else np.zeros((2, 2))
        self.warm_start = cfg.mpc.warm_start
        self.solver = cfg.mpc.solver
        self._nx, self._nu = 2 * (N + 1), N
        self._hard = self._build(soft=False)
        self._shift = self._build_shift()
        self._soft: dict | None = None  # built on first need
        self.infeasible_steps = 0
        self.calls = 0
        self.last_status = ""
        self.last_iterations = 0
        self.last_solver_seconds = float("nan")
        self.reset()

    # -- construction ------------------------------------------------------------------------------------------

    def _build(self, soft: bool) -> dict:
        """Build the NLP once. Decision vector z = [x_0 .. x_N (2(N+1)), u_0 .. u_{N-1} (N), slacks (soft only)]."""
        N, g_ = self.horizon, self.gamma
        X = ca.SX.sym("X", 2, N + 1)
        U = ca.SX.sym("U", 1, N)
        p = ca.SX.sym("p", 2)
        nh = len(self._bounds.hard)
        S = ca.SX.sym("S", nh, N) if soft else ca.SX(0, N)
        J = 0
        g = [X[:, 0] - p]
        for k in range(N):
            J += g_**k * _stage_cost(X[:, k], U[:, k], self._q, self._r, self._bounds)  # discounted eq. (3)
            g.append(X[:, k + 1] - _eq67(X[:, k], U[:, k]))  # eq. (67), w = 0 in the prediction
        J += g_**N * ca.bilin(ca.DM(self.P), X[:, N], X[:, N])  # terminal cost gamma^N x_N'Px_N
        lbg = [0.0] * (2 * (N + 1))
        ubg = [0.0] * (2 * (N + 1))
        lbx = np.full(self._nx + self._nu, -np.inf)
        ubx = np.full(self._nx + self._nu, np.inf)
        lbx[self._nx :], ubx[self._nx :] = -self.u_bar, self.u_bar  # hard input bounds
        if soft:
            for j, (i, b) in enumerate(self._bounds.hard):
                for k in range(N):
                    g += [X[i, k + 1] - S[j, k], -X[i, k + 1] - S[j, k]]  # |x_i| <= b + s, s >= 0
                    lbg += [-np.inf, -np.inf]
                    ubg += [b, b]
            J += _SOFT_L1 * ca.sum1(ca.vec(S)) + _SOFT_L2 * ca.sumsqr(S)
            lbx = np.concatenate([lbx, np.zeros(nh * N)])
            ubx = np.concatenate([ubx, np.full(nh * N, np.inf)])
        else:
            for i, b in self._bounds.hard:  # hard state bounds on x_1 .. x_N
                lbx[2 * 1 + i : self._nx : 2] = -b
                ubx[2 * 1 + i : self._nx : 2] = b
        z = ca.vertcat(ca.vec(X), ca.vec(U), ca.vec(S))
        nlp = {"x": z, "p": p, "f": J, "g": ca.vertcat(*g)}
        lbg, ubg = np.array(lbg), np.array(ubg)
        if self.solver == "rti" and not soft:  # the soft fallback is solved by IPOPT to tolerance
            solver = ca.nlpsol("mpc_rti", "sqpmethod", nlp, _rti_options())
            return self._problem(solver, lbx, ubx, lbg, ubg, nh)
        opts = _ipopt_options(self.cfg.mpc.max_iter, self.cfg.mpc.tol)
        if self.warm_start and not soft:  # the soft fallback starts without duals
            opts.update(
                {
                    "ipopt.warm_start_init_point": "yes",
                    "ipopt.warm_start_bound_push": 1e-6,
                    "ipopt.warm_start_mult_bound_push": 1e-6,
                    "ipopt.mu_init": 1e-3,
                }
            )
        solver = ca.nlpsol("mpc_soft" if soft else "mpc", "ipopt", nlp, opts)
        return self._problem(solver, lbx, ubx, lbg, ubg, nh)

    @staticmethod
    def _problem(solver, lbx: np.ndarray, ubx: np.ndarray, lbg: np.ndarray, ubg: np.ndarray, nh: int) -> dict:
        """A built NLP: its solver, bounds (numpy) and the bounds as CasADi matrices, converted once (numpy's
        conversion on every call cost 0.1-0.2 ms of a 0.45 ms real-time iteration, measured)."""
        bounds = {"lbx": ca.DM(lbx), "ubx": ca.DM(ubx), "lbg": ca.DM(lbg), "ubg": ca.DM(ubg)}
        return {"solver": solver, "lbx": lbx, "ubx": ubx, "lbg": lbg, "ubg": ubg, "nh": nh, "bounds": bounds}

    # -- guesses -----------------------------------------------------------------------------------------------

    def _lqr_input(self, x: np.ndarray) -> float:
        return float(np.clip(-(self.K @ x)[0], -self.u_bar, self.u_bar))

    def _step67(self, x: np.ndarray, u: float) -> np.ndarray:
        return auv_model.eq67(x, np.array([u]), np.zeros(1))

    def _cold_guess(self, x: np.ndarray) -> np.ndarray:
        """Clipped-LQR rollout of eq. (67) from x. Returns z (2(N+1) + N,)."""
        X = np.empty((self.horizon + 1, 2))
        U = np.empty(self.horizon)
        X[0] = x
        for k in range(self.horizon):
            U[k] = self._lqr_input(X[k])
            X[k + 1] = self._step67(X[k], U[k])
        return np.concatenate([X.ravel(), U])

    def _build_shift(self) -> ca.Function:
        """The next step's warm start as one CasADi function (z, lam_x, lam_g, x) -> (z0, lam_x0, lam_g0), on the
        hard problem's layout: the previous solution shifted by one step, x_0 replaced by the measurement x and
        extended by the clipped-LQR input and its eq. (67) step; the bound duals shifted (x_0's zero), the last ones
        repeated; the dynamics duals shifted after x_0's. CasADi matrices in and out: no numpy round trip (its
        conversions were most of a real-time iteration's call)."""
        N, nx = self.horizon, self._nx
        z, lam_x, lam_g = ca.SX.sym("z", nx + N), ca.SX.sym("lam_x", nx + N), ca.SX.sym("lam_g", nx)
        x = ca.SX.sym("x", 2)
        x_last = z[2 * N : nx]
        u_last = ca.fmin(ca.fmax(-(self.K[0, 0] * x_last[0] + self.K[0, 1] * x_last[1]), -self.u_bar), self.u_bar)
        z0 = ca.vertcat(x, z[4:nx], _eq67(x_last, u_last), z[nx + 1 :], u_last)
        lam_x0 = ca.vertcat(ca.DM.zeros(2), lam_x[4:nx], lam_x[2 * N : nx], lam_x[nx + 1 :], lam_x[nx + N - 1])
        lam_g0 = ca.vertcat(lam_g[:2], lam_g[4:nx], lam_g[2 * N : nx])
        return ca.Function("mpc_shift", [z, lam_x, lam_g, x], [z0, lam_x0, lam_g0])

    # -- public ------------------------------------------------------------------------------------------------

    def reset(self) -> None:
        """Forget the warm start (the next call starts from a clipped-LQR rollout)."""
        self._z: np.ndarray | ca.DM | None = None  # the last solution and its duals (CasADi's after a hard solve)
        self._lam_x: np.ndarray | ca.DM | None = None
        self._lam_g: np.ndarray | ca.DM | None = None

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """The MPC input for the state x: (2,) or (1, 2). Returns u: (1,), clipped to |u| <= u_bar."""
        x = np.asarray(x, dtype=float).reshape(2)
        self.calls += 1
        if not np.all(np.isfinite(x)):
            self.infeasible_steps += 1
            self.last_status, self.last_iterations = "nonfinite_state", 0
            return np.zeros(1)
        if self.warm_start and self._z is not None:
            z0, lam_x0, lam_g0 = self._shift(self._z, self._lam_x, self._lam_g, x)
            args = {"x0": z0, "p": x, "lam_x0": lam_x0, "lam_g0": lam_g0}
        else:
            z0 = self._cold_guess(x)
            args = {"x0": z0, "p": x}
        H = self._hard
        sol = H["solver"](**H["bounds"], **args)
        stats = H["solver"].stats()
        status = stats["return_status"]
        self.last_iterations = int(stats.get("iter_count", 0))
        self.last_solver_seconds = float(stats.get("t_wall_total", np.nan))
        z = sol["x"].full().ravel()
        if self.solver == "rti":  # one SQP step: a failed QP shows as an iterate outside the bounds
            inside = np.all(z >= H["lbx"] - _RTI_FEAS_TOL) and np.all(z <= H["ubx"] + _RTI_FEAS_TOL)
            ok = status in _RTI_OK and bool(inside)
        else:
            ok = status in _OK
        if ok and np.all(np.isfinite(z)):
            self.last_status = status
            self._z, self._lam_x, self._lam_g = sol["x"], sol["lam_x"], sol["lam_g"]
            return np.array([np.clip(z[self._nx], -self.u_bar, self.u_bar)])
        return self._fallback(x, np.asarray(z0, dtype=float).ravel(), status)

    def _fallback(self, x: np.ndarray, z0: np.ndarray, hard_status: str) -> np.ndarray:
        """Soft-constrained solve after a failed hard one; then the iterate or the LQR input. Never raises."""
        self.infeasible_steps += 1
        try:
            if self._soft is None:
                self._soft = self._build(soft=True)
            S = self._soft
            s0 = np.zeros(S["nh"] * self.horizon)
            sol = S["solver"](x0=np.concatenate([z0, s0]), p=x, lbx=S["lbx"], ubx=S["ubx"], lbg=S["lbg"], ubg=S["ubg"])
            stats = S["solver"].stats()
            self.last_iterations += int(stats.get("iter_count", 0))
            z = np.asarray(sol["x"]).ravel()[: self._nx + self._nu]
            if np.all(np.isfinite(z)):
                self.last_status = f"soft:{stats['return_status']}"
                # keep the primal for the next warm start, but not the soft problem's duals (other structure)
                self._z, self._lam_x, self._lam_g = z, np.zeros_like(z), np.zeros(2 * (self.horizon + 1))
                return np.array([np.clip(z[self._nx], -self.u_bar, self.u_bar)])
        except Exception:  # the controller must always return an input
            pass
        self.last_status = f"lqr:{hard_status}"
        self.reset()
        return np.array([self._lqr_input(x)])


# ----------------------------------------------------------------------------------------------------------------
# the plant's reference optimum


@dataclass(frozen=True)
class PlantConstants:
    """Constants of eq. (66) read from the MuJoCo model (after overrides).

    (I_zz - N_rdot) r_dot = -d1 r - d2 r|r| + k_u u + k_w w, with inertia = I_zz + armature.
    """

    inertia: float
    d1: float
    d2: float
    k_u: float
    k_w: float
    dt: float

    @classmethod
    def from_model(cls, model: mujoco.MjModel) -> PlantConstants:
        jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, "yaw")
        bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "hull")
        rud = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, "rudder")
        dist = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, "disturbance")
        dof = model.jnt_dofadr[jid]
        return cls(
            inertia=float(model.body_inertia[bid][2] + model.dof_armature[dof]),
            d1=float(model.dof_damping[dof]),
            d2=float(model.dof_dampingpoly[dof][0]),
            k_u=float(model.actuator_gear[rud][0]),
            k_w=float(model.actuator_gear[dist][0]),
            dt=control_period(model),
        )


def _ode66(c: PlantConstants, x: ca.SX, u: ca.SX, w: float = 0.0) -> ca.SX:
    """eq. (66): [psi_dot, r_dot]. x: (2,), u: scalar."""
    r = x[1]
    return ca.vertcat(r, (-c.d1 * r - c.d2 * r * ca.fabs(r) + c.k_u * u + c.k_w * w) / c.inertia)  # eq. (66)


def _rk4_period(c: PlantConstants, x: ca.SX, u: ca.SX, substeps: int) -> ca.SX:
    """One control period of eq. (66) by RK4 with ``substeps`` steps, controls held, w = 0."""
    h = c.dt / substeps
    for _ in range(substeps):
        k1 = _ode66(c, x, u)
        k2 = _ode66(c, x + 0.5 * h * k1, u)
        k3 = _ode66(c, x + 0.5 * h * k2, u)
        k4 = _ode66(c, x + h * k3, u)
        x = x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


class ReferenceNLP:
    """The constrained open-loop optimum on the plant (ODE eq. 66 with the MJCF's constants), w = 0, as one
    multiple-shooting NLP built once and parameterised by the start state (solve it from many states).

    min sum_{t<T} gamma^t U(x_t, u_t, 0) (eq. 3), x_{t+1} = RK4 of eq. (66) over one control period, |u_t| <= u_bar,
    and for t = 1..T the hard state box tightened by ``margin`` (absolute, in the components' units),
    |x_{t,i}| <= b_i - margin; ``unconstrained=True`` drops the state box.

    Args:
        cfg: the experiment (problem and plant sections; plant overrides are honoured).
        horizon: number of control steps T.
        margin: tightening of the hard state bounds.
        unconstrained: drop the state box (input bound kept).
        kernel: a robust viability kernel (``sadp_mf.viability.Kernel``) for |w| <= A: the states x_1..x_T must
            also lie in it, L(r_t) <= psi_t <= U(r_t) (linear interpolation of its rows; the kernel's own cell rule
            is slightly stricter). This is the robust optimum: the cheapest nominal trajectory from every state of
            which some input keeps the box against every disturbance |w| <= A.
        substeps: RK4 steps per control period.
        tol, max_iter: IPOPT settings.
    """

    def __init__(
        self,
        cfg: Config,
        horizon: int = 200,
        margin: float = 0.0,
        *,
        unconstrained: bool = False,
        kernel=None,
        substeps: int = 8,
        tol: float = 1e-10,
        max_iter: int = 1000,
    ):
        c = PlantConstants.from_model(load_model(cfg.plant.xml, cfg.plant.overrides))
        q = np.asarray(cfg.problem.Q, dtype=float)
        r = np.asarray(cfg.problem.R, dtype=float)
        bounds = _Bounds.of(cfg.problem, margin)
        self.u_bar = float(cfg.problem.input_bound[0])
        gamma = cfg.problem.gamma
        T = self.horizon = horizon

        xs, us = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
        self.F = ca.Function("F", [xs, us], [_rk4_period(c, xs, us[0], substeps)])
        L = ca.Function("L", [xs, us], [_stage_cost(xs, us, q, r, bounds)])
        X = ca.SX.sym("X", 2, T + 1)
        U = ca.SX.sym("U", 1, T)
        P = ca.SX.sym("x_init", 2)
        J = 0
        g = [X[:, 0] - P]
        for t in range(T):
            J += gamma**t * L(X[:, t], U[:, t])  # discounted eq. (3)
            g.append(X[:, t + 1] - self.F(X[:, t], U[:, t]))  # eq. (66), one control period
        self.nx = nx = 2 * (T + 1)
        self.lbx = np.full(nx + T, -np.inf)
        self.ubx = np.full(nx + T, np.inf)
        self.lbx[nx:], self.ubx[nx:] = -self.u_bar, self.u_bar
        if not unconstrained:
            for i, b in bounds.hard:
                self.lbx[2 + i : nx : 2], self.ubx[2 + i : nx : 2] = -b, b
        self.lbg, self.ubg = [0.0] * (2 * (T + 1)), [0.0] * (2 * (T + 1))
        if kernel is not None:
            rows = np.asarray(kernel.r_nodes, dtype=float)
            big = float(kernel.bounds[0]) + 1.0  # an empty row (L = +inf, U = -inf) as finite values the NLP can use
            lower = np.nan_to_num(np.asarray(kernel.lower, dtype=float), posinf=big, neginf=-big)
            upper = np.nan_to_num(np.asarray(kernel.upper, dtype=float), posinf=big, neginf=-big)
            lo = ca.interpolant("kernel_lower", "linear", [rows], lower)
            hi = ca.interpolant("kernel_upper", "linear", [rows], upper)
            for t in range(1, T + 1):
                g += [X[0, t] - lo(X[1, t]), hi(X[1, t]) - X[0, t]]  # L(r) <= psi <= U(r)
                self.lbg += [0.0, 0.0]
                self.ubg += [np.inf, np.inf]
        self.solver = ca.nlpsol(
            "reference",
            "ipopt",
            {"x": ca.vertcat(ca.vec(X), ca.vec(U)), "f": J, "g": ca.vertcat(*g), "p": P},
            _ipopt_options(max_iter, tol),
        )
        _, self.K = terminal_lqr(cfg.problem)

    def solve(self, x0: np.ndarray) -> dict:
        """The optimum from x0 (2,): dict with ``discounted_cost``, ``states`` (T+1, 2), ``inputs`` (T,),
        ``max_abs_psi``, ``min_psi``, ``status`` (IPOPT return status), ``success``."""
        T, nx = self.horizon, self.nx
        x_init = np.asarray(x0, dtype=float).reshape(2)
        # initial guess: the clipped discounted-LQR rollout of the plant, projected into the box
        Xg, Ug = np.empty((T + 1, 2)), np.empty(T)
        Xg[0] = x_init
        for t in range(T):
            Ug[t] = np.clip(-(self.K @ Xg[t])[0], -self.u_bar, self.u_bar)
            Xg[t + 1] = np.asarray(self.F(Xg[t], Ug[t])).ravel()
        z0 = np.concatenate([np.clip(Xg.ravel(), self.lbx[:nx], self.ubx[:nx]), Ug])
        sol = self.solver(x0=z0, p=x_init, lbx=self.lbx, ubx=self.ubx, lbg=self.lbg, ubg=self.ubg)
        status = self.solver.stats()["return_status"]
        z = np.asarray(sol["x"]).ravel()
        states = z[:nx].reshape(T + 1, 2)
        return {
            "discounted_cost": float(sol["f"]),
            "states": states,
            "inputs": z[nx:],
            "max_abs_psi": float(np.max(np.abs(states[:, 0]))),
            "min_psi": float(np.min(states[:, 0])),
            "status": status,
            "success": status in _OK,
        }


def reference_optimum(
    cfg: Config,
    x0: np.ndarray | None = None,
    horizon: int = 200,
    margin: float = 0.0,
    *,
    unconstrained: bool = False,
    kernel=None,
    substeps: int = 8,
    tol: float = 1e-10,
    max_iter: int = 1000,
) -> dict:
    """The constrained open-loop optimum from x0 (None: ``cfg.problem.x0``) on the plant: ``ReferenceNLP`` built
    and solved once. Returns its ``solve`` dict plus ``solve_seconds`` (build + solve)."""
    t_start = time.perf_counter()
    nlp = ReferenceNLP(
        cfg, horizon, margin, unconstrained=unconstrained, kernel=kernel, substeps=substeps, tol=tol, max_iter=max_iter
    )
    out = nlp.solve(cfg.problem.x0 if x0 is None else x0)
    return {**out, "solve_seconds": time.perf_counter() - t_start}
