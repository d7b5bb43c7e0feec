"""Typed, validated experiment configuration: one frozen model mirroring the YAML, loading, overrides, digests.

Every field carries a docstring (pydantic reads them as field descriptions). Unknown keys, wrong types and
out-of-range values are refused with a :class:`~sadp_mf.errors.UserError` that names the file, the key and what is
allowed; the CLI prints it on one line and exits with status 2.
"""

from __future__ import annotations

import hashlib
import json
import reprlib
import typing
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, ValidationInfo, field_validator, model_validator

from sadp_mf.atomic import atomic_write
from sadp_mf.errors import UserError

PositiveFloat = Annotated[float, Field(gt=0)]
PositiveInt = Annotated[int, Field(ge=1)]


def _allows_bool(annotation: Any) -> bool:
    """Whether a field's annotation takes a boolean anywhere (bool itself, in a union, a list or Annotated)."""
    if annotation is bool:
        return True
    return any(_allows_bool(a) for a in typing.get_args(annotation) if a is not type(None))


class _Section(BaseModel):
    # allow_inf_nan=False: every float field (and every float in a list) must be finite: .inf / .nan are refused
    # where they would otherwise reach a division (pim.delta), a weight (problem.Q) or a comparison that NaN
    # silently passes (problem.x0)
    model_config = ConfigDict(extra="forbid", frozen=True, use_attribute_docstrings=True, allow_inf_nan=False)

    @field_validator("*", mode="before")
    @classmethod
    def _no_bool_for_a_number(cls, value: Any, info: ValidationInfo) -> Any:
        """pydantic's lax mode reads true as 1 (an int) or 1.0 (a float): refused wherever a bool is not meant."""
        field = cls.model_fields.get(info.field_name or "")
        if field is None:
            return value
        items = value if isinstance(value, list) else [value]
        if any(isinstance(v, bool) for v in items) and not _allows_bool(field.annotation):
            raise ValueError("a boolean is not allowed here (a number or text is meant)")
        if field.annotation in (bool, bool | None) and not isinstance(value, bool | None):
            raise ValueError("expected true or false")  # not 1, 0, "yes", "off", which lax mode would read
        return value


class PlantOverrides(_Section):
    """Multiplicative changes to the MJCF plant's constants (model-mismatch studies); 1.0 leaves them as in the XML."""

    damping_scale: PositiveFloat = 1.0
    """Scales both the linear (13.66) and quadratic (10.37) yaw damping."""
    rudder_gain_scale: PositiveFloat = 1.0
    """Scales the rudder moment gain N_delta u_x^2 (7.103)."""
    added_mass_scale: PositiveFloat = 1.0
    """Scales the added-mass armature -N_rdot (53.87)."""


class PlantConfig(_Section):
    """The plant: an MJCF file and the overrides applied to it after loading."""

    xml: str | None = None
    """Path of the MJCF model; null uses the package's assets/auv_yaw.xml."""
    overrides: PlantOverrides = PlantOverrides()
    """Changes applied to the loaded model (the learner never sees them)."""


class StateConstraint(_Section):
    """One bound |x_index| <= bound on a state component."""

    name: str
    """Readable name of the component, e.g. psi."""
    index: Annotated[int, Field(ge=0)]
    """Index of the component in the state vector [psi, r]."""
    bound: PositiveFloat
    """The bound, in the component's units (rad or rad/s)."""
    kind: Literal["hard", "soft"] = "hard"
    """hard: part of h(x) and the PIM constraint; soft: a penalty weight * relu(|x_i|/bound - 1)^2 in U."""
    weight: Annotated[float, Field(ge=0)] = 0.0
    """Penalty weight of a soft constraint (ignored for hard ones)."""


class ProblemConfig(_Section):
    """The optimal-control problem: utility eq. (3), discount, bounds, the evaluation start state."""

    Q: list[PositiveFloat] = [0.5, 1.0]
    """Diagonal of the state weight Q of eq. (3)."""
    R: list[PositiveFloat] = [1.0]
    """Diagonal of the input weight R of eq. (3)."""
    beta: PositiveFloat = 0.014
    """Disturbance attenuation beta of eq. (3); the disturbance is rewarded by -beta w'w."""
    gamma: Annotated[float, Field(gt=0, le=1)] = 0.95
    """Discount factor of eq. (2), in (0, 1]."""
    input_bound: list[PositiveFloat] = [0.79]
    """|u_p| <= input_bound[p] (rad), hard through the actor's tanh saturation (eq. 46)."""
    omega_max: PositiveFloat = 0.05
    """Bound |w| <= omega_max of the disturbance policy (eq. 60)."""
    state_constraints: list[StateConstraint] = [
        StateConstraint(name="psi", index=0, bound=0.348),
        StateConstraint(name="r", index=1, bound=0.348),
    ]
    """The state box; hard constraints are aggregated into the single inequality h(x) <= 0 (eq. 12)."""
    x0: list[float] = [0.3, -0.3]
    """Initial state of the evaluation run, [psi, r]."""
    omega_low: list[float] = [-0.348, -0.348]
    """Lower corner of the box Omega from which initial states are drawn."""
    omega_high: list[float] = [0.348, 0.348]
    """Upper corner of the box Omega."""

    @model_validator(mode="after")
    def _shapes(self) -> ProblemConfig:
        n = len(self.Q)
        for key in ("x0", "omega_low", "omega_high"):
            if len(getattr(self, key)) != n:
                raise ValueError(f"{key} must have {n} entries (one per state), got {len(getattr(self, key))}")
        if len(self.R) != len(self.input_bound):
            raise ValueError("R and input_bound must have one entry per input")
        if any(lo >= hi for lo, hi in zip(self.omega_low, self.omega_high, strict=True)):
            raise ValueError("omega_low must be below omega_high in every component")
        for c in self.state_constraints:
            if c.index >= n:
                raise ValueError(f"state constraint {c.name!r}: index {c.index} must be < {n}")
        return self


class DisturbanceSpec(_Section):
    """A disturbance process: none, uniform +-amplitude, Gaussian N(0, variance), or the learned policy."""

    kind: Literal["none", "uniform", "gauss", "policy"] = "uniform"
    """none | uniform | gauss | policy (the learned worst-case disturbance network)."""
    amplitude: Annotated[float, Field(ge=0)] = 0.05
    """Half-width of the uniform disturbance."""
    variance: Annotated[float, Field(ge=0)] = 0.001
    """Variance of the Gaussian disturbance."""


class DataConfig(_Section):
    """Collection of the buffer D_M (Remark 8)."""

    transitions: PositiveInt = 100_000
    """Number M of transitions in D_M."""
    episode_steps: PositiveInt = 20
    """Control steps per episode; each episode starts from a fresh state drawn uniformly in Omega."""
    parallel: PositiveInt = 5000
    """Plant instances stepped together in one batched MuJoCo rollout."""
    threads: PositiveInt = 2
    """Threads of the MuJoCo rollout pool."""
    behaviour: Literal["uniform", "policy_noise"] = "uniform"
    """uniform: u ~ U(-u_bar, u_bar); policy_noise: a given policy plus Gaussian noise (clipped to the bound)."""
    noise_std: Annotated[float, Field(ge=0)] = 0.2
    """Standard deviation of the exploration noise of policy_noise, in rad."""
    disturbance: DisturbanceSpec = DisturbanceSpec()
    """Disturbance applied while collecting."""
    buffer: str | None = None
    """Path of an existing HDF5 buffer to reuse instead of collecting; must exist."""


class NetworksConfig(_Section):
    """Sizes and activations of the approximators (paper: 4-16-1, 2-16-1, 2-16-1)."""

    critic: list[PositiveInt] = [16]
    """Hidden widths of the critic V(x, u, w), eq. (41)."""
    critic_activation: Literal["tanh", "relu", "elu", "softplus"] = "tanh"
    """Hidden activation of the critic (eq. (48) differentiates a tanh)."""
    critic_features: Literal["linear", "quadratic"] = "quadratic"
    """Inputs of the critic's hidden layer: the scaled (x, u, w), or those plus their pairwise products."""
    constraint_features: Literal["linear", "quadratic"] = "linear"
    """Inputs of the constraint-cost network's hidden layer."""
    constraint_head: Literal["value", "sequence"] = "value"
    """Output of the constraint-cost network: J_c itself, or the rollout's h(x_{t+1}) .. h(x_{t+N_c}) aggregated
    into J_c (nets.py; needs constraint.expectile 0.5). Model-free only; no effect with pim.method: gradient."""
    actor: list[PositiveInt] = [16]
    """Hidden widths of the actor u(x), eq. (46)."""
    actor_activation: Literal["tanh", "relu", "elu", "softplus"] = "relu"
    """Hidden activation of the actor (paper: ReLU); the output is u_bar * tanh."""
    actor_odd: bool = False
    """The actor odd by construction, u(-x) = -u(x) (nets.Actor): for a plant with f(-x, -u) = -f(x, u) (the AUV's,
    whose optimal law is odd); not for a plant without that symmetry."""
    disturbance: list[PositiveInt] = [16]
    """Hidden widths of the disturbance policy w(x), eq. (60)."""
    constraint: list[PositiveInt] = [64, 64]
    """Hidden widths of the constraint-cost network J_c(x, u, w), eq. (62) (size not stated in the paper)."""
    dynamics: list[PositiveInt] = [32]
    """Hidden widths of each member of the learned dynamics ensemble (model-free, learned_dynamics)."""
    dynamics_members: PositiveInt = 3
    """Members of the learned dynamics ensemble."""
    constraint_dtype: Literal["float32", "float64"] = "float32"
    """Precision of the constraint-cost network (model-free; its inputs and outputs stay float64)."""
    dynamics_dtype: Literal["float32", "float64"] = "float32"
    """Precision of the learned dynamics ensemble (model-free; it predicts the float64 state's change)."""


class DynamicsFitConfig(_Section):
    """Fitting the learned dynamics model to D_M (model-free)."""

    lr: PositiveFloat = 1e-2
    """Adam learning rate (cosine-annealed to zero)."""
    steps: PositiveInt = 3000
    """Gradient steps."""
    batch: PositiveInt = 256
    """Minibatch size."""
    holdout: Annotated[float, Field(gt=0, lt=1)] = 0.1
    """Fraction of D_M held out to report the one-step error."""


class PEVConfig(_Section):
    """Policy evaluation, eqs. (40), (42)-(45)."""

    lr: PositiveFloat = 5e-3
    """Adam learning rate alpha_c of the critic."""
    n_p: PositiveInt | None = 30
    """Prediction steps N_p of the multi-step target (40); null: Monte Carlo (N_p -> infinity, Remark 8)."""
    mc_tolerance: PositiveFloat = 1e-4
    """With n_p null, rollouts run until gamma^T < mc_tolerance."""
    eps: PositiveFloat = 1e-6
    """Threshold eps_j: the inner loop stops when the mean |V_{j+1} - V_j| < eps_j."""
    max_iters: PositiveInt = 10
    """j_N, the cap on inner iterations."""
    steps_per_iter: PositiveInt = 60
    """Adam steps per inner iteration."""
    minibatch: PositiveInt = 1024
    """Minibatch of the critic and constraint-cost regressions."""
    max_residual: PositiveFloat = 1e3
    """A PEV residual above this (an exploding critic) stops the run as diverged."""
    policy_action_fraction: Annotated[float, Field(ge=0, le=1)] = 0.5
    """Share of PEV samples that take the policy's action plus noise (the rest take the buffer's action)."""
    action_noise: Annotated[float, Field(ge=0)] = 0.1
    """Std (rad) of the noise on the policy's action in those samples, so that grad_u V is learned."""


class ConstraintConfig(_Section):
    """The CBF-shaped safe cost J_c over N_c steps, eqs. (10)-(12), (62)-(65)."""

    n_c: PositiveInt = 25
    """Prediction steps N_c; must cover the braking distance (r changes by at most ~0.017 rad/s per step)."""
    gamma_c: Annotated[float, Field(gt=0, le=1)] = 0.3
    """Conservativeness gamma_c of the CBF condition (10)."""
    temperature: PositiveFloat = 0.002
    """tau of the log-sum-exp bound of the max over the horizon in J_c."""
    adversary: Literal["extremes", "opposing", "learned"] = "extremes"
    """Disturbance of the J_c rollouts, J_c the max over them: extremes (w = +omega_m and w = -omega_m held, two
    rollouts), opposing (w = -omega_m sign(u), against the rudder) or learned (the disturbance policy, eq. 60)."""
    action_noise: Annotated[float, Field(ge=0)] = 0.05
    """Std (rad) of the noise on the policy's action in the J_c network's training tuples (model-free)."""
    tolerance: Annotated[float, Field(gt=-1, lt=1)] = 0.0
    """The PIM keeps J_c <= tolerance at the constraint states, J_c written for the box tightened to h <= tolerance
    (h units, 1 = the box's half-width). Negative: a margin inside the box (-0.02: 0.007 rad); positive: a violation."""
    admission: float | None = None
    """A pool state becomes a constraint state if the initial policy's J_c there is <= admission (None: the
    tolerance); it must be >= the tolerance, and above it only with the ratchet (which holds such a state)."""
    ratchet: bool = True
    """A constraint state whose current J_c is above the tolerance is held to that J_c (it may not get worse) instead
    of the tolerance. Off: every state is held to the tolerance (a recovery step when one exceeds it)."""
    ratchet_slack: Annotated[float, Field(ge=0)] = 0.0
    """How much a state held by the ratchet may rise in one PIM (h units): room for the second-order rise of a
    step along many pinned states at once. It can accumulate over iterations (at most pi_iterations times)."""
    ratchet_ceiling: Annotated[float, Field(ge=0)] | None = None
    """Stops the ratchet's slack at a state's J_c under the initial policy (by rollouts at admission, at least the
    tolerance) plus this (h units), checked as ceiling_by says; needs the ratchet. None: no ceiling."""
    ceiling_by: Literal["network", "rollouts"] = "network"
    """How ratchet_ceiling is checked: network (the J_c network's value; a state above its ceiling is held), or
    rollouts (N_c-step rollouts through the mode's source each PI iteration; such a state is pushed back)."""
    lr: PositiveFloat = 2e-3
    """Adam learning rate alpha_s of the constraint-cost network."""
    fit_active_share: Annotated[float, Field(ge=0, le=1)] = 0.0
    """Share of the constraint states in the J_c network's training tuples taken as those nearest their bound
    (largest J_c - bound) at the last PIM, the rest uniform; 0: all uniform. Model-free only; needs the ratchet."""
    expectile: Annotated[float, Field(ge=0.5, lt=1)] = 0.5
    """Expectile tau of the J_c network's fit (model-free only): its squared error weighs tau where the network is
    below its target (unsafe), 1 - tau above. 0.5: least squares (networks.constraint_head: sequence needs it)."""
    slope_weight: Annotated[float, Field(ge=0)] = 0.0
    """Model-free: weight (rad^2) of the squared error of the J_c network's action slope dJ_c/du against its
    targets' beside the squared error of J_c (the slopes: of the learned model's rollouts, or with Monte-Carlo
    returns of paired plant episodes, sadp/returns.py); 0: values only. The PIM moves the actor along that slope
    (``pev._regress_slopes``)."""

    @model_validator(mode="after")
    def _admission_above_tolerance(self):
        if self.admission is not None:
            if self.admission < self.tolerance:
                raise ValueError(f"admission {self.admission} must be >= tolerance {self.tolerance}")
            if self.admission > self.tolerance and not self.ratchet:
                raise ValueError("admission above the tolerance needs ratchet: true (the run would start infeasible)")
        if self.ratchet_ceiling is not None and not self.ratchet:
            raise ValueError("ratchet_ceiling needs ratchet: true (it caps the ratchet's slack)")
        if self.fit_active_share > 0 and not self.ratchet:
            raise ValueError("fit_active_share needs ratchet: true (the states' distance to their bound comes from it)")
        if self.ceiling_by == "rollouts" and self.ratchet_ceiling is None:
            raise ValueError("ceiling_by: rollouts needs a ratchet_ceiling (it measures that ceiling)")
        return self

    steps: PositiveInt = 300
    """Adam steps of the constraint-cost fit per PI iteration."""
    minibatch: PositiveInt | None = None
    """Rows per Adam step of the constraint-cost fit (model-free). None: pev.minibatch."""
    warmup_steps: PositiveInt = 3000
    """Adam steps of the first constraint-cost fit, on the initial policy, before the first PIM (model-free)."""


class PIMConfig(_Section):
    """The constrained policy improvement, eqs. (24)-(29), (47)-(59) (or its state-wise Lagrangian), and the
    disturbance update."""

    method: Literal["trust_region", "lagrangian", "gradient"] = "trust_region"
    """trust_region: SADP's constrained PIM, the paper's dual step (58)-(59); lagrangian: problem (47) by Adam on its
    augmented Lagrangian, a multiplier per constraint state; gradient: no constraint (ADHDP baseline, ref. [55])."""
    actor_lr: PositiveFloat = 1e-3
    """Adam learning rate of the actor with methods gradient and lagrangian."""
    actor_steps: PositiveInt = 20
    """Adam steps of the actor per PI iteration with methods gradient and lagrangian."""
    penalty: PositiveFloat = 100.0
    """lagrangian: rho of the augmented Lagrangian, per constraint state (1 / h units^2); each PIM ends with the
    multipliers' update lambda_k <- max(0, lambda_k + rho (J_c(x_k) - bound_k))."""
    proximal: Annotated[float, Field(ge=0)] = 1.0
    """lagrangian: weight of D(u, u_i) = E||u - u_i||^2 (eq. 26) in the objective (1 / rad^2): the trust region as
    a penalty, so that a step stays where the critic was fitted."""
    edge_proximal: Annotated[float, Field(ge=0)] = 0.0
    """lagrangian: weight of E||u - u_i||^2 over the PIM's constraint states near their bound, beside `proximal`
    (1 / rad^2): small moves where the one-step J_c network misses the successors' actions (docs/experiments.md)."""
    max_rise: Annotated[float, Field(ge=0)] | None = None
    """lagrangian: the move is also shortened until no constraint state's J_c - bound exceeds max(0, its value at
    u_i) + max_rise, by the PIM's own constraint (h units; else u_i is kept). None: no such check."""
    objective_dtype: Literal["float64", "float32"] = "float64"
    """lagrangian: precision of the Adam steps' objective and D over the PIM's states (float32: their gradient on
    float32 copies of the actor and critic, the constraint's pieces, Adam, the merit and the trust region float64)."""

    delta: PositiveFloat = 5e-3
    """Trust-region size delta of D(u, u_i) = E||u - u_i||^2 <= delta (rad^2)."""
    damping: PositiveFloat = 1e-2
    """Damping added to the Gauss-Newton Hessian H of D so that it is positive definite."""
    cg_iters: PositiveInt = 25
    """Conjugate-gradient iterations for H^-1 g and H^-1 b."""
    backtracks: PositiveInt = 12
    """Maximum backtracking steps of the line search."""
    backtrack_ratio: Annotated[float, Field(gt=0, lt=1)] = 0.7
    """Step shrink factor per backtrack."""
    disturbance_lr: PositiveFloat = 5e-3
    """Adam learning rate alpha_w of the disturbance network (gradient ascent, eq. 61)."""
    disturbance_steps: PositiveInt = 20
    """Ascent steps of the disturbance network per PI iteration."""
    constraint_margin: Annotated[float, Field(ge=0)] = 0.005
    """Each linearised PIM piece must satisfy c_k + b_k'Delta <= -min(constraint_margin, a quarter of what the trust
    region can do to piece k) (h units); if the margins alone make the subproblem infeasible, it is solved without."""
    pieces: PositiveInt = 32
    """The max over the constraint states is linearised by its nearly active pieces, at most this many (1: by the
    current maximiser alone, the plain CPO step)."""
    piece_window: Annotated[float, Field(ge=0)] = 0.02
    """States whose J_c is within this (h units) of the max are the nearly active pieces."""
    cut_rounds: Annotated[int, Field(ge=0)] = 0
    """Cutting-plane rounds: the states that end above their bound at the proposed step join the bundle (up to
    `pieces` per round) and the subproblem is solved again. 0: the bundle of the nearly active pieces only."""
    newton: bool = False
    """From a feasible point, shorten the step to the minimum of the objective's quadratic model along it (curvature
    by a double-backward pass through the critic) before the line search. Off: the step to the trust region's edge."""
    max_infeasible: PositiveInt = 10
    """Consecutive infeasible (recovery) PIM steps that stop the run as diverged."""


class RefineConfig(_Section):
    """Refinement of the returned policy after the policy iteration over many initial states (beyond the paper; off
    by default), through the learner's model (eq. (67) model-based, the learned ensemble model-free), the
    constraint by N_c-step J_c rollouts through the same model (sadp/refine.py): an actor fitted to optimal
    trajectories (method trajectories) or the policy's own closed-loop cost minimised (closed_loop)."""

    method: Literal["closed_loop", "trajectories"] = "closed_loop"
    """closed_loop: the policy's closed-loop cost minimised, J_c held by a penalty; trajectories: an actor fitted to
    open-loop optimal trajectories in a tightened box, tightened further where its closed loop ends above its bound."""
    steps: Annotated[int, Field(ge=0)] = 0
    """closed_loop: loss evaluations (a forward and backward pass each, line searches included); trajectories: iLQR
    iterations at most per round (each start stops when converged). 0: off (the returned policy is SADP's)."""
    margin: PositiveFloat = 0.005
    """trajectories: the box of a start's trajectory is tolerance - margin, lowered by margin each round its
    closed loop ends above its bound (h units)."""
    omega_starts: Annotated[int, Field(ge=0)] = 0
    """trajectories: starts added to ``starts``, drawn uniformly in Omega (problem.omega_low/high), held or not:
    they cover the box's edge in every direction of motion (least violation where the box cannot be kept)."""
    rounds: PositiveInt = 5
    """trajectories: at most this many rounds of trajectories, fit and check."""
    hidden: list[PositiveInt] | None = None
    """Hidden widths of the refined actor, distilled from SADP's before the refinement (e.g. [64, 64]); None:
    SADP's actor itself is refined."""
    distil_steps: PositiveInt = 3000
    """Adam steps of the distillation onto the wider actor (with hidden); trajectories: of each round's fit."""
    penalty: PositiveFloat = 1e4
    """closed_loop: weight of sum_x relu(J_c(x) - bound(x))^2 over the constraint states; trajectories: of
    sum_t relu(h(x_t) - level)^2 in each trajectory's problem."""
    dtype: Literal["float32", "float64"] = "float32"
    """Precision of the refinement's rollouts (the actor, the model, the adversaries); the refined actor is returned,
    and the report is computed by the learner's own model, in the learner's precision."""
    reselect: PositiveInt = 10
    """closed_loop: the penalised states are re-chosen every ``reselect`` L-BFGS iterations (a round of at least
    two; its history is kept across rounds unless one makes no progress, see sadp/refine.py)."""
    history: PositiveInt = 20
    """closed_loop: L-BFGS's history size."""
    horizon: PositiveInt = 100
    """Steps of the model rollouts whose discounted cost is minimised (gamma^100 ~ 6e-3 at 0.95)."""
    starts: PositiveInt = 512
    """Initial states of the objective: drawn from the constraint states, every second one shrunk towards the
    origin (sadp/refine.py, start_states)."""
    states_file: str | None = None
    """A .npy file of initial states (N, n) to refine over instead (a user's own operating states)."""
    active: PositiveFloat = 0.03
    """closed_loop: only the constraint states with J_c above bound - active (h units) are penalised, re-chosen every
    ``reselect``; every fifth round scans all states, the others those then within 4 * active of their bound."""
    gamma_c: Annotated[float, Field(gt=0, le=1)] | None = None
    """The CBF decay of the refinement's J_c (constraint.py); None: constraint.gamma_c. 1 asks only that every
    step of the horizon stays in the tightened box; below 1 the approach to it is slowed to that rate per step."""
    temperature: PositiveFloat | None = None
    """The log-sum-exp temperature of the refinement's J_c (constraint.py; it exceeds the max over the horizon by
    at most temperature * log N_c, a margin in h units); None: constraint.temperature."""
    tolerance: Annotated[float, Field(le=0)] | None = None
    """The refinement's tightened box (h units, <= 0): its J_c is written for h <= tolerance and bounded by it where
    the returned policy's own J_c is below it (constraint.py). None: constraint.tolerance."""


class ReturnsConfig(_Section):
    """The Monte-Carlo-return mode (mode: model_free, training.targets: monte_carlo): the critic and the J_c
    network fitted to the returns and CBF aggregates of on-policy episodes on the plant, kept in bounded replay
    buffers and reused across PI iterations (sadp/returns.py). No effect in the other modes."""

    episodes: PositiveInt = 256
    """Value episodes per PI iteration, each from a fresh state uniform in Omega: an exploratory first input
    (half the policy's plus pev.action_noise, half uniform in the input and disturbance bounds), then (u_i, w_i)."""
    episode_steps: Annotated[int, Field(ge=2)] = 30
    """Control steps T of a value episode; its tail beyond T is bootstrapped with the critic."""
    lam: Annotated[float, Field(ge=0, le=1)] = 0.9
    """lambda of the critic's lambda-return targets (1: the discounted sum plus gamma^(T - t) V(x_T); 0: one-step TD),
    recomputed every inner iteration with the current policy pair and the previous inner iteration's critic (eq. 44)."""
    capacity: PositiveInt = 1024
    """Value episodes the replay buffer holds (episodes * the PI iterations kept); when full, the oldest are
    overwritten first."""
    constraint_episodes: PositiveInt = 128
    """Constraint states per PI iteration from which an N_c-step episode runs with w held at +omega_m and at
    -omega_m, the first input the policy's plus constraint.action_noise: the J_c network's targets (eq. (64))."""
    constraint_capacity: PositiveInt = 2048
    """Constraint episodes the second replay buffer holds (2 * constraint_episodes * the PI iterations kept, and
    at the start the newest of the pool's episodes under the initial policy); oldest overwritten first."""
    constraint_lam: Annotated[float, Field(ge=0, le=1)] | None = None
    """None: the J_c fit on each stored constraint episode's start, its target the episode's own h sequence (stale
    by the episode's age). A value: on every step of every stored episode, the h-sequence lambda-targets (R2) with
    the network's bootstraps under the current policy, recomputed before each fit (networks.constraint_head:
    sequence)."""
    value_slope_weight: Annotated[float, Field(ge=0)] = 0.0
    """Each value episode also runs with each first input moved by 1e-6 (the rest the same): the pair's difference
    is the plant's d G_0 / d u_0 (the tail by the critic), which the critic's action slope then matches with this
    weight beside its values at the episodes' starts (u^2 units). 0: values only."""
    continuation_steps: Annotated[int, Field(ge=0)] = 0
    """K: the PIM's J_c at each constraint state adds the first-order effect of the new policy's inputs at the
    first K successors along the state's latest plant episode (sadp/continuation.py, (C1); networks.constraint_head:
    sequence). 0: the plain J_c(x, u'(x)) of the network."""


class TrainingConfig(_Section):
    """The outer loop of Algorithm 1."""

    targets: Literal["learned_dynamics", "monte_carlo"] = "learned_dynamics"
    """Model-free source of PEV and J_c targets: a learned dynamics model, or rollouts on the MuJoCo plant."""
    pi_iterations: PositiveInt = 40
    """i_N, the cap on policy iterations."""
    select: Literal["last", "model_cost", "state_cost"] = "last"
    """The returned policy: last (Algorithm 1), or among the iterates (initial policy included) whose PIM ended no less
    feasible than the last one's and whose predicted path from x0 stays in the box, by the learner's own source over
    eval_steps, the one of lowest discounted nominal cost from x0 (model_cost) or of lowest mean cost over
    select_states constraint states, each relative to the initial policy's cost from it (state_cost; without
    constraint states, the cost from x0)."""
    select_states: PositiveInt = 256
    """select: state_cost: constraint states (drawn by a generator of their own from the seed) whose predicted costs
    score the iterates."""
    select_screen_steps: PositiveInt | None = None
    """select: model_cost or state_cost only: the cheapest candidate whose closed loop (the learner's source, w =
    +omega_m and -omega_m held this many steps) keeps every constraint state the initial policy keeps is returned.
    None: off."""
    threads: PositiveInt = 1
    """Torch threads of the learner and of the whole run's torch work; the MuJoCo rollout pool has ``data.threads``."""
    constraint_worker: bool = False
    """Fit the J_c network in a worker process while PEV runs, and with Monte-Carlo targets the value episodes too
    (model-free, pim.method not gradient, not with returns.constraint_lam; else no effect). Bit for bit the same
    run: left out of the digest (resume or compare with it switched)."""
    borrow_worker_threads: bool = False
    """In the initialisation and from the J_c fit's result to the next fit (the bounds, the PIM, the disturbance,
    the bookkeeping) the learner runs on twice training.threads: the worker's, idle then (or, without the worker,
    those it would take; so constraint_worker stays bit for bit). Faster only alone on the machine: other runs on
    the same cores oversubscribe them. Not bit for bit against it off at the Monte-Carlo file's sizes
    (docs/design.md)."""
    min_pi_iterations: Annotated[int, Field(ge=0)] = 5
    """Iterations run before the convergence test may stop the loop."""
    delta_v_eps: PositiveFloat = 1e-6
    """DeltaV_eps: stop when the mean |V_{i+1} - V_i| over the monitor states is below it."""
    batch: PositiveInt = 4096
    """Start tuples drawn from D_M per PI iteration."""
    initial_q_scale: PositiveFloat = 30.0
    """The initial admissible policy is a saturated LQR of an identified linear model with Q scaled by this."""
    initial_gain: list[list[float]] | None = None
    """The gain K (m rows of n) of a given initial law u = u_bar tanh(-K x / u_bar), an operator's brake (required with
    targets: monte_carlo). None: the LQR gain of a linear model with Q scaled by initial_q_scale."""
    constraint_pool: PositiveInt = 4096
    """States drawn inside the box to find the constraint states (those the initial policy keeps safe)."""
    pool_states: Literal["buffer", "omega"] = "buffer"
    """Where the constraint pool is drawn inside the box: buffer (D_M's states) or omega (uniformly over Omega; required
    with targets: monte_carlo). The pool's states are query points of the mode's source: they need not be visited."""
    pool_edge_fraction: Annotated[float, Field(ge=0, le=1)] = 0.0
    """Share of the pool drawn near the box's boundary (h(x) > -pool_edge_width), the rest uniformly; 0: none."""
    pool_edge_width: Annotated[float, Field(gt=0, le=1)] = 0.05
    """Width (h units) of the boundary layer of pool_edge_fraction."""
    initial_fit_steps: PositiveInt = 800
    """Adam steps fitting the actor to the initial policy."""

    @model_validator(mode="after")
    def _screen_needs_selection(self):
        if self.select_screen_steps is not None and self.select == "last":
            raise ValueError("select_screen_steps needs select: model_cost or state_cost (it screens the selected one)")
        return self


class MPCConfig(_Section):
    """The nonlinear MPC baseline (CasADi; IPOPT or real-time iteration) with the prediction model eq. (67)."""

    solver: Literal["ipopt", "rti"] = "ipopt"
    """ipopt: each step's NLP solved to tolerance; rti: real-time iteration, one SQP step (CasADi sqpmethod, qrqp)."""
    horizon: PositiveInt = 60
    """Prediction horizon N in control steps."""
    terminal_cost: Literal["none", "lqr"] = "lqr"
    """Terminal cost: none, or the discounted LQR value x'Px of the linearised eq. (67)."""
    max_iter: PositiveInt = 200
    """IPOPT iteration limit per control step (solver ipopt)."""
    warm_start: bool = True
    """Initialise each solve with the previous solution shifted by one step."""
    tol: PositiveFloat = 1e-8
    """IPOPT tolerance (solver ipopt)."""


def _check_states_file(path: str, n: int) -> None:
    """refine.states_file must be a .npy of finite states (N, n), N >= 1, read without pickles."""
    try:
        x = np.load(path, allow_pickle=False)
    except Exception as e:  # noqa: BLE001 - any unreadable file is the same user mistake
        raise ValueError(f"refine.states_file {path!r}: not a readable .npy array ({type(e).__name__})") from None
    real = isinstance(x, np.ndarray) and (np.issubdtype(x.dtype, np.floating) or np.issubdtype(x.dtype, np.integer))
    if not real or x.ndim != 2 or x.shape[0] < 1 or x.shape[1] != n:
        got = f"{x.dtype} {x.shape}" if isinstance(x, np.ndarray) else type(x).__name__
        raise ValueError(f"refine.states_file {path!r}: needs a real array (N, {n}), got {got}")
    if not np.isfinite(x).all():
        raise ValueError(f"refine.states_file {path!r}: holds non-finite states")


class Config(_Section):
    """One experiment."""

    name: str = "experiment"
    """Name of the experiment, used in run directories and tables."""
    seed: Annotated[int, Field(ge=0)] = 0
    """Seed of every random generator of the run."""
    mode: Literal["model_based", "model_free"] = "model_free"
    """model_based: targets and gradients through the analytic model eq. (67); model_free: from data only."""
    plant: PlantConfig = PlantConfig()
    """The MuJoCo plant."""
    problem: ProblemConfig = ProblemConfig()
    """The control problem."""
    data: DataConfig = DataConfig()
    """The buffer D_M."""
    networks: NetworksConfig = NetworksConfig()
    """Approximator sizes."""
    dynamics: DynamicsFitConfig = DynamicsFitConfig()
    """Fit of the learned dynamics model (model-free)."""
    pev: PEVConfig = PEVConfig()
    """Policy evaluation."""
    constraint: ConstraintConfig = ConstraintConfig()
    """The safe cost J_c."""
    pim: PIMConfig = PIMConfig()
    """Constrained policy improvement."""
    training: TrainingConfig = TrainingConfig()
    """The PI loop."""
    returns: ReturnsConfig = ReturnsConfig()
    """Episodes and replay buffers of the Monte-Carlo-return mode (training.targets: monte_carlo)."""
    refine: RefineConfig = RefineConfig()
    """Refinement of the returned policy over initial states (beyond the paper; both modes, the learner's model)."""
    mpc: MPCConfig = MPCConfig()
    """The MPC baseline (used by experiments/auv_mpc.yaml and the comparisons)."""
    eval_steps: PositiveInt = 300
    """Control steps of the closed-loop evaluation from x0."""
    eval_gap_states: Annotated[int, Field(ge=0)] = 32
    """Initial states of the optimality gap in metrics.json (sadp_mf.optimality; `verify --optimality N` for
    more); 0: none."""

    @model_validator(mode="after")
    def _refine_through_a_model(self):
        no_model = self.mode == "model_free" and self.training.targets != "learned_dynamics"
        if self.refine.steps and (self.pim.method == "gradient" or no_model):
            raise ValueError(
                "refine.steps > 0 needs a constrained PIM (pim.method: trust_region or lagrangian) and a model to roll "
                "through: mode: model_based "
                "(eq. 67) or model_free with training.targets: learned_dynamics (monte_carlo has no differentiable "
                "model)"
            )
        if self.refine.states_file is not None:
            _check_states_file(self.refine.states_file, len(self.problem.Q))
        return self

    @model_validator(mode="after")
    def _monte_carlo_without_a_model(self):
        t = self.training
        n, m = len(self.problem.Q), len(self.problem.R)
        if t.initial_gain is not None and (len(t.initial_gain) != m or any(len(row) != n for row in t.initial_gain)):
            raise ValueError(f"training.initial_gain must be {m} row(s) of {n} numbers (u = -K x)")
        if self.mode == "model_free" and t.targets == "monte_carlo":
            if t.initial_gain is None:
                raise ValueError(
                    "training.targets: monte_carlo needs training.initial_gain (no model to design the initial "
                    "policy from)"
                )
            if t.pool_states != "omega":
                raise ValueError(
                    "training.targets: monte_carlo needs training.pool_states: omega (an episode starts only where "
                    "an operator can start one, not mid-way through a buffer episode)"
                )
        return self

    @model_validator(mode="after")
    def _slopes_need_a_network(self):
        if self.constraint.slope_weight and self.mode != "model_free":
            raise ValueError("constraint.slope_weight needs mode: model_free (model_based fits no J_c network)")
        return self

    @model_validator(mode="after")
    def _sequence_options_need_the_sequence_head(self):
        if self.returns.continuation_steps >= self.constraint.n_c:
            raise ValueError(
                f"returns.continuation_steps {self.returns.continuation_steps} must be below constraint.n_c "
                f"{self.constraint.n_c} (a successor's input moves the steps after it)"
            )
        if self.networks.constraint_head == "sequence":
            return self
        if self.returns.constraint_lam is not None:
            raise ValueError(
                "returns.constraint_lam needs networks.constraint_head: sequence (the lambda-targets bootstrap the "
                "h sequence of the successor state)"
            )
        if self.returns.continuation_steps:
            raise ValueError(
                "returns.continuation_steps needs networks.constraint_head: sequence (each successor's input "
                "moves the later steps of the h sequence)"
            )
        return self

    @model_validator(mode="after")
    def _sequence_head_without_expectile(self):
        if self.networks.constraint_head == "sequence" and self.constraint.expectile != 0.5:
            raise ValueError(
                "constraint.expectile needs networks.constraint_head: value (the sequence head regresses h per step)"
            )
        return self

    @model_validator(mode="after")
    def _seed_fits_the_generators(self):
        if self.seed >= 2**63:  # torch's generators take seed + 2 as a 64-bit integer
            raise ValueError(f"seed {self.seed} must be below 2**63")
        return self

    @property
    def state_dim(self) -> int:
        return len(self.problem.Q)

    @property
    def action_dim(self) -> int:
        return len(self.problem.R)


# ----------------------------------------------------------------------------------------------------------------
# loading, overrides, digests


def _format_loc(loc: tuple[Any, ...]) -> str:
    return ".".join(str(p) for p in loc) if loc else "(top level)"


_REPR = reprlib.Repr()  # keyword arguments only from Python 3.12
_REPR.maxlist, _REPR.maxdict, _REPR.maxstring, _REPR.maxother, _REPR.maxlevel = 6, 6, 60, 60, 1


def _short_repr(value: Any) -> str:
    """repr of a (possibly huge or alias-shared) value, cut short: an error line stays one short line."""
    return _REPR.repr(value)


def _format_error(source: str, err: ValidationError) -> str:
    first = err.errors()[0]
    loc = _format_loc(first["loc"])
    kind = first["type"]
    if kind == "extra_forbidden":
        return f"{source}: unknown key {loc!r}"
    msg = first["msg"].removeprefix("Value error, ")
    if "input" in first and kind not in ("missing",) and not isinstance(first["input"], dict):
        msg = f"{msg} (got {_short_repr(first['input'])})"
    more = f" (+{len(err.errors()) - 1} more)" if len(err.errors()) > 1 else ""
    return f"{source}: {loc}: {msg}{more}"


def parse_overrides(pairs: list[str] | None) -> list[tuple[list[str], Any]]:
    """Parse ``key.sub=value`` strings; values are read as YAML scalars or lists (``gamma=0.9``, ``Q=[1,2]``)."""
    out = []
    for pair in pairs or []:
        if "=" not in pair:
            raise UserError(f"--set {pair!r}: expected key=value, e.g. --set problem.gamma=0.9")
        key, _, raw = pair.partition("=")
        key = key.strip()
        if not key:
            raise UserError(f"--set {pair!r}: empty key")
        try:
            value = yaml.safe_load(raw) if raw.strip() else None
        except yaml.YAMLError:
            raise UserError(f"--set {pair!r}: value {raw!r} is not a valid YAML scalar or list") from None
        out.append((key.split("."), value))
    return out


def _apply(raw: dict, path: list[str], value: Any, known: type[BaseModel], source: str) -> None:
    node, model = raw, known
    for i, part in enumerate(path):
        fields = model.model_fields if model is not None else None
        if fields is not None and part not in fields:
            allowed = ", ".join(sorted(fields))
            raise UserError(f"--set {'.'.join(path)}: unknown key {part!r} (allowed here: {allowed})")
        if i == len(path) - 1:
            node[part] = value
            return
        sub = node.get(part)
        if sub is None:
            sub = node[part] = {}
        elif isinstance(sub, BaseModel):
            sub = node[part] = sub.model_dump()
        elif not isinstance(sub, dict):
            raise UserError(f"--set {'.'.join(path)}: {part!r} is not a section")
        node = sub
        ann = fields[part].annotation if fields is not None else None
        model = ann if isinstance(ann, type) and issubclass(ann, BaseModel) else None


# libyaml's safe loader when PyYAML has it: a 0.8 MB file in 7 s with the pure-Python one (measured), the same
# YAML 1.1 types and the same refusal of !!python tags
_SafeLoader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)
MAX_CONFIG_BYTES = 1_000_000
"""A config is a few kB of YAML; a larger file is refused before parsing (PyYAML takes seconds per MB)."""


def read_config_file(path: str | Path) -> dict:
    """The raw mapping of a YAML config file, after checking that it is what it claims: an existing regular file
    of at most MAX_CONFIG_BYTES of UTF-8 text (no NUL byte) whose top level is a mapping.

    Raises:
        UserError: naming the file and what is wrong (not found, a directory, too large, binary, not UTF-8,
            malformed YAML with its line and column, nested too deeply, not a mapping).
    """
    path = Path(path)
    if not path.exists():
        raise UserError(f"{path}: config file not found")
    if path.is_dir():
        raise UserError(f"{path}: is a directory, not a config file (give an experiment YAML)")
    if not path.is_file():
        raise UserError(f"{path}: not a regular file (a config is a YAML text file)")
    try:
        size = path.stat().st_size
        if size > MAX_CONFIG_BYTES:
            raise UserError(f"{path}: {size} bytes; a config is YAML text of at most {MAX_CONFIG_BYTES} bytes")
        with open(path, "rb") as fh:
            data = fh.read(MAX_CONFIG_BYTES + 1)  # never more, even if the file grows meanwhile
    except OSError as e:
        raise UserError(f"{path}: cannot be read ({e.strerror or e})") from None
    if len(data) > MAX_CONFIG_BYTES:
        raise UserError(f"{path}: more than {MAX_CONFIG_BYTES} bytes; a config is YAML text of at most that")
    nul = data.find(b"\0")
    if nul >= 0:
        raise UserError(f"{path}: a binary file (NUL byte at offset {nul}), not YAML text")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise UserError(f"{path}: not UTF-8 text (byte 0x{data[e.start]:02x} at offset {e.start})") from None
    try:
        raw = yaml.load(text, Loader=_SafeLoader)  # noqa: S506 - a safe loader (no python tags)
    except yaml.MarkedYAMLError as e:
        mark = e.problem_mark
        where = f"line {mark.line + 1}, column {mark.column + 1}" if mark else "unknown position"
        raise UserError(f"{path}: malformed YAML at {where}: {e.problem}") from None
    except yaml.YAMLError as e:
        raise UserError(f"{path}: malformed YAML: {str(e).splitlines()[0] if str(e) else type(e).__name__}") from None
    except RecursionError:
        raise UserError(f"{path}: YAML nested too deeply to be a config") from None
    if raw is None:
        return {}
    if not isinstance(raw, dict):
        raise UserError(f"{path}: the top level must be a mapping of keys, got {type(raw).__name__}")
    return raw


def load_config(path: str | Path, overrides: list[str] | None = None) -> Config:
    """Load, override and validate an experiment YAML.

    Args:
        path: the YAML file.
        overrides: ``key.sub=value`` strings applied before validation (the CLI's ``--set``).

    Raises:
        UserError: a missing file, malformed YAML (with line and column), an unknown key, a wrong type or an
            out-of-range value; the message names the file and the key.
    """
    path = Path(path)
    return config_from_dict(apply_overrides(read_config_file(path), overrides, str(path)), source=str(path))


def apply_overrides(raw: dict, overrides: list[str] | None, source: str) -> dict:
    """``raw`` (a config's plain dict) with the ``key.sub=value`` strings applied, in place; returns it."""
    for key, value in parse_overrides(overrides):
        _apply(raw, key, value, Config, source)
    return raw


def config_from_dict(raw: dict, source: str = "<config>") -> Config:
    """Validate a plain dict (e.g. a resolved config read back from a run directory)."""
    try:
        cfg = Config.model_validate(raw)
    except ValidationError as e:
        raise UserError(_format_error(source, e)) from None
    if cfg.data.buffer is not None and Path(cfg.data.buffer).is_dir():
        raise UserError(f"{source}: data.buffer: {cfg.data.buffer!r} is a directory, not an HDF5 buffer file")
    if cfg.data.buffer is not None and not Path(cfg.data.buffer).is_file():
        raise UserError(f"{source}: data.buffer: file {cfg.data.buffer!r} does not exist")
    return cfg


def min_transitions(cfg: Config) -> int:
    """The fewest transitions a run can be trained on: twice the unknowns of the least-squares identification of
    the initial policy's linear model (x_next on [x, u, w, 1], 5 for the AUV: 10); the dynamics fit's holdout
    comes out of them. Fewer ended in an IndexError (1) or a "diverged" exit (2) that was the user's mistake."""
    return 2 * (cfg.state_dim + cfg.action_dim + 1 + 1)


def check_trainable(cfg: Config, transitions: int | None = None, source: str = "data.transitions") -> None:
    """Refuse a buffer too small to train on (``transitions``: a reused buffer's size; default the config's)."""
    m = cfg.data.transitions if transitions is None else transitions
    need = min_transitions(cfg)
    if m < need:
        raise UserError(
            f"{source}: {m} transitions; a run needs at least {need} (twice the {need // 2} unknowns of the "
            "linear identification of the initial policy)"
        )


def config_to_dict(cfg: Config) -> dict:
    return cfg.model_dump(mode="json")


# Keys that cannot change a result (tested bit for bit), left out of the digest: a run can be resumed, or reused
# by compare, with them switched.
RESULT_NEUTRAL = (("training", "constraint_worker"),)


def config_digest(cfg: Config) -> str:
    """SHA-256 of the resolved config's canonical JSON, without the RESULT_NEUTRAL keys."""
    d = config_to_dict(cfg)
    for section, key in RESULT_NEUTRAL:
        d[section].pop(key, None)
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()


def write_resolved(cfg: Config, directory: str | Path, name: str = "config.yaml") -> Path:
    """Write the resolved config (every default filled in) beside an output."""
    out = Path(directory) / name
    text = yaml.safe_dump(config_to_dict(cfg), sort_keys=False)
    return atomic_write(out, lambda tmp: Path(tmp).write_text(text))  # never half a config.yaml to resume from
