import os
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "disable")

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "experiments" / "smoke.yaml"


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


@pytest.fixture
def smoke_cfg():
    from sadp_mf.config import load_config

    return load_config(SMOKE)
