"""The AUV as a dm_control task (Physics + Task + factory) and as a TorchRL environment.

Observation ``x = [psi, r]``; action ``delta_r`` (rad, bounded by the rudder's ctrlrange); the disturbance
``omega`` is its own input, set with :meth:`CourseTask.set_disturbance` or drawn by a disturbance process each
step. Reward is ``-U(x_t, u_t, w_t)`` (eq. 3): dm_control maximises rewards, we minimise costs.

Examples:
    >>> import numpy as np
    >>> from sadp_mf.config import Config
    >>> env = make_env(Config(), rng=np.random.default_rng(0), time_limit_steps=5)
    >>> ts = env.reset()
    >>> ts.observation["x"].shape
    (2,)
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from dm_control import mujoco as dm_mujoco
from dm_control.rl import control
from dm_control.suite import base
from dm_env import specs

from sadp_mf.config import Config
from sadp_mf.plants import auv
from sadp_mf.problem import Utility, make_utility


class Physics(dm_mujoco.Physics):
    """Physics of the AUV with named accessors."""

    def yaw(self) -> float:
        """Returns the yaw angle psi (rad)."""
        return float(self.named.data.qpos[auv._JOINT][0])

    def yaw_rate(self) -> float:
        """Returns the yaw rate r (rad/s)."""
        return float(self.named.data.qvel[auv._JOINT][0])

    def state_vector(self) -> np.ndarray:
        """Returns x = [psi, r]."""
        return np.array([self.yaw(), self.yaw_rate()])

    def set_state_vector(self, x: np.ndarray) -> None:
        """Puts the hull in the state x = [psi, r] at rest otherwise."""
        self.named.data.qpos[auv._JOINT] = x[0]
        self.named.data.qvel[auv._JOINT] = x[1]

    def set_inputs(self, delta_r: float, omega: float) -> None:
        """Sets the rudder angle (rad) and the disturbance input."""
        self.named.data.ctrl[auv._RUDDER] = delta_r
        self.named.data.ctrl[auv._DISTURBANCE] = omega


DisturbanceFn = Callable[[np.ndarray, np.random.Generator], float]


class CourseTask(base.Task):
    """Regulate the course to psi = 0 from initial states drawn uniformly in the box Omega.

    Args:
        utility: U(x, u, w) of eq. (3); the reward is -U.
        omega_low, omega_high: corners of Omega.
        rng: the task's generator (dm_control's legacy RandomState is not used for sampling).
        disturbance: w = disturbance(x, rng) each step, or None for w = 0 (see :meth:`set_disturbance`).
        x0: a fixed initial state instead of sampling Omega.
    """

    def __init__(
        self,
        utility: Utility,
        omega_low,
        omega_high,
        *,
        rng: np.random.Generator,
        disturbance: DisturbanceFn | None = None,
        x0=None,
        action_bound: float = 0.79,
    ):
        super().__init__(random=0)
        self._utility = utility
        self._low, self._high = np.asarray(omega_low), np.asarray(omega_high)
        self._rng = rng
        self._disturbance = disturbance
        self._x0 = None if x0 is None else np.asarray(x0, dtype=float)
        self._bound = action_bound
        self._w = 0.0
        self._last = (np.zeros(2), 0.0, 0.0)

    def set_disturbance(self, w: float) -> None:
        """Holds the disturbance input at w from the next step on (when no disturbance process is given)."""
        self._w = float(w)

    def initialize_episode(self, physics: Physics) -> None:
        x = self._x0 if self._x0 is not None else self._rng.uniform(self._low, self._high)
        physics.set_state_vector(x)
        physics.set_inputs(0.0, 0.0)

    def action_spec(self, physics: Physics) -> specs.BoundedArray:
        return specs.BoundedArray((1,), np.float64, -self._bound, self._bound, name="delta_r")

    def before_step(self, action, physics: Physics) -> None:
        x = physics.state_vector()
        u = float(np.clip(np.asarray(action).reshape(-1)[0], -self._bound, self._bound))
        w = self._disturbance(x, self._rng) if self._disturbance is not None else self._w
        physics.set_inputs(u, w)
        self._last = (x, u, w)

    def get_observation(self, physics: Physics) -> dict:
        return {"x": physics.state_vector()}

    def get_reward(self, physics: Physics) -> float:
        x, u, w = self._last
        return -float(self._utility(x, np.array([u]), np.array([w])))  # reward = -U, eq. (3)


def make_env(
    cfg: Config,
    *,
    rng: np.random.Generator,
    time_limit_steps: int | None = None,
    disturbance: DisturbanceFn | None = None,
    x0=None,
) -> control.Environment:
    """A dm_control Environment of the experiment's AUV: control period from the MJCF, time limit in steps."""
    model = auv.load_model(cfg.plant.xml, cfg.plant.overrides)
    physics = Physics.from_model(dm_mujoco.wrapper.MjModel(model))
    dt = auv.control_period(model)
    task = CourseTask(
        make_utility(cfg.problem),
        cfg.problem.omega_low,
        cfg.problem.omega_high,
        rng=rng,
        disturbance=disturbance,
        x0=x0,
        action_bound=float(cfg.problem.input_bound[0]),
    )
    steps = cfg.eval_steps if time_limit_steps is None else time_limit_steps
    # a hair under steps * dt, so that float rounding cannot add a step to the limit
    return control.Environment(physics, task, time_limit=steps * dt * (1 - 1e-9), control_timestep=dt)


def make_torchrl_env(cfg: Config, *, rng: np.random.Generator, **kwargs):
    """The same environment as a TorchRL ``DMControlWrapper`` (observation key ``x``, action ``delta_r``)."""
    from torchrl.envs import DMControlWrapper  # ~3 s to import; only this wrapper needs it, not make_env

    return DMControlWrapper(make_env(cfg, rng=rng, **kwargs))
