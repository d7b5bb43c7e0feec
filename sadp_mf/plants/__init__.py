"""Plants: the interface (base), the MuJoCo AUV (auv, auv_env) and its analytic discrete model eq. (67)."""

import os

os.environ.setdefault("MUJOCO_GL", "disable")  # we never render: no X display, no EGL context needed

from sadp_mf.plants.base import Plant, StateBox  # noqa: E402

__all__ = ["Plant", "StateBox"]
