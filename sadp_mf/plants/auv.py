"""The AUV course (yaw) plant: MJCF model, dm_control Physics/Task/Environment, TorchRL wrapper, batched plant.

Physical constants live in ``assets/auv_yaw.xml``; nothing here repeats them. State is read by name.
"""

from __future__ import annotations

import contextlib
import hashlib
from importlib import resources
from pathlib import Path

import mujoco
import numpy as np
from mujoco import rollout

from sadp_mf.config import Config, PlantOverrides
from sadp_mf.errors import UserError
from sadp_mf.plants.base import Plant, StateBox
from sadp_mf.problem import make_box

_ASSET = Path(str(resources.files("sadp_mf.assets") / "auv_yaw.xml"))  # assets/ (see pyproject.toml)
_JOINT = "yaw"
_RUDDER = "rudder"
_DISTURBANCE = "disturbance"


def default_xml() -> Path:
    """Path of the package's MJCF model of the AUV's yaw dynamics."""
    return _ASSET


def load_model(xml: str | Path | None = None, overrides: PlantOverrides | None = None) -> mujoco.MjModel:
    """Load the MJCF model and apply the multiplicative overrides (model-mismatch studies)."""
    path = Path(xml) if xml is not None else _ASSET
    if not path.is_file():
        raise UserError(f"plant.xml: MJCF file {str(path)!r} not found")
    try:
        model = mujoco.MjModel.from_xml_path(str(path))
    except ValueError as e:
        raise UserError(f"plant.xml: {path}: {str(e).splitlines()[0]}") from None
    for name in (_RUDDER, _DISTURBANCE):
        if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, name) < 0:
            raise UserError(f"plant.xml: {path}: no actuator named {name!r}")
    if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, _JOINT) < 0:
        raise UserError(f"plant.xml: {path}: no joint named {_JOINT!r}")
    if overrides is not None:
        dof = model.jnt_dofadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, _JOINT)]
        model.dof_damping[dof] *= overrides.damping_scale
        model.dof_dampingpoly[dof] *= overrides.damping_scale
        model.dof_armature[dof] *= overrides.added_mass_scale
        model.actuator_gear[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, _RUDDER), 0] *= (
            overrides.rudder_gain_scale
        )
    return model


def control_period(model: mujoco.MjModel) -> float:
    """The control period (s) stored in the MJCF as the custom numeric 'control_period'."""
    return float(model.numeric("control_period").data[0])


def _xml_digest(path: Path, overrides: PlantOverrides | None) -> str:
    h = hashlib.sha256(path.read_bytes())
    if overrides is not None:
        h.update(overrides.model_dump_json().encode())
    return h.hexdigest()


class AUVPlant(Plant):
    """The MuJoCo AUV as a batched plant: B instances stepped together by ``mujoco.rollout``.

    The controls are held over the physics substeps of one control period. ``step`` costs one rollout call
    (threads from a persistent pool), not a Python loop over substeps.

    Args:
        box: the state constraint h(x) <= 0.
        xml: MJCF path (None: the package asset).
        overrides: plant changes unknown to the learner.
        threads: threads of the rollout pool.
    """

    state_names = ("psi", "r")
    action_names = ("delta_r",)
    disturbance_names = ("omega",)

    def __init__(self, box: StateBox, *, xml=None, overrides: PlantOverrides | None = None, threads: int = 1):
        self.box = box
        self.xml_path = Path(xml) if xml is not None else _ASSET
        self.model = load_model(self.xml_path, overrides)
        self.xml_digest = _xml_digest(self.xml_path, overrides)
        self.dt = control_period(self.model)
        self.substeps = int(round(self.dt / self.model.opt.timestep))
        if abs(self.substeps * self.model.opt.timestep - self.dt) > 1e-9:
            raise UserError(f"plant.xml: control_period {self.dt} is not a multiple of the timestep")
        m = self.model
        jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, _JOINT)
        self._rudder = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, _RUDDER)
        self._dist = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, _DISTURBANCE)
        self.action_bound = np.array([m.actuator_ctrlrange[self._rudder, 1]])
        self._spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        self._nstate = mujoco.mj_stateSize(m, self._spec)
        before_qpos = mujoco.mj_stateSize(m, mujoco.mjtState.mjSTATE_TIME)
        before_qvel = mujoco.mj_stateSize(m, mujoco.mjtState.mjSTATE_TIME | mujoco.mjtState.mjSTATE_QPOS)
        self._col_psi = before_qpos + m.jnt_qposadr[jid]
        self._col_r = before_qvel + m.jnt_dofadr[jid]
        self._threads = max(1, threads)
        self._datas = [mujoco.MjData(m) for _ in range(self._threads)]
        self._pool = rollout.Rollout(nthread=self._threads) if self._threads > 1 else None
        self._state = np.zeros((0, self._nstate))
        self._serial = False

    @contextlib.contextmanager
    def serial(self):
        before, self._serial = self._serial, True
        try:
            yield
        finally:
            self._serial = before

    def reset(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64).reshape(-1, 2)
        self._state = np.zeros((x.shape[0], self._nstate))
        self._state[:, self._col_psi] = x[:, 0]
        self._state[:, self._col_r] = x[:, 1]
        return x.copy()

    def step(self, u: np.ndarray, w: np.ndarray) -> np.ndarray:
        B = self._state.shape[0]
        ctrl = np.zeros((B, 1, self.model.nu))
        ctrl[:, 0, self._rudder] = np.asarray(u, dtype=np.float64).reshape(B)
        ctrl[:, 0, self._dist] = np.asarray(w, dtype=np.float64).reshape(B)
        ctrl = np.repeat(ctrl, self.substeps, axis=1)  # controls held over the substeps
        if self._pool is not None and B > 1 and not self._serial:
            states, _ = self._pool.rollout(self.model, self._datas, self._state, ctrl)
        else:
            states, _ = rollout.rollout(self.model, self._datas[0], self._state, ctrl)
        self._state = states[:, -1].copy()
        return self.state

    @property
    def state(self) -> np.ndarray:
        """Current states [psi, r] of the instances, (B, 2)."""
        return np.stack([self._state[:, self._col_psi], self._state[:, self._col_r]], axis=1)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.close()
            self._pool = None

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass


def make_plant(cfg: Config, threads: int | None = None) -> AUVPlant:
    """The plant of an experiment config."""
    plant = AUVPlant(
        make_box(cfg.problem),
        xml=cfg.plant.xml,
        overrides=cfg.plant.overrides,
        threads=cfg.data.threads if threads is None else threads,
    )
    bound = np.asarray(cfg.problem.input_bound)
    if np.any(bound > plant.action_bound + 1e-12):
        raise UserError(
            f"problem.input_bound {list(bound)} exceeds the rudder's ctrlrange {list(plant.action_bound)} in the MJCF"
        )
    return plant
