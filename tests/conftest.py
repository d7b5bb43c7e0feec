import os
from pathlib import Path

import numpy as np
import pytest
import torch

os.environ.setdefault("MUJOCO_GL", "disable")
if "SADP_MF_CACHE" not in os.environ:  # the optimality references of the tests stay out of the user's cache
    import tempfile

    os.environ["SADP_MF_CACHE"] = tempfile.mkdtemp(prefix="sadp-mf-test-cache-")

from sadp_mf.config import load_config  # noqa: E402

# one torch thread, as every run sets it (training.threads: 1): the learners built in this process (smoke_learner)
# otherwise take torch's default, a thread per core, until the first run of the session sets 1 - a test's speed
# depended on the tests before it, and with the cores shared (another job, a busy CI machine) torch's spinning
# threads made a smoke learner several times slower (measured 23 s against 4 s)
torch.set_num_threads(1)

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "experiments" / "smoke.yaml"


def _exit_code(args) -> int:
    """``sadp-mf ARGS...`` in this process: its exit code. Any exception other than SystemExit (what a traceback
    would show in a separate process) propagates and fails the test."""
    import sys

    from sadp_mf.cli import main

    argv, sys.argv = sys.argv, ["sadp-mf", *map(str, args)]
    try:
        main()
        return 0
    except SystemExit as e:
        return e.code if isinstance(e.code, int) else 1
    finally:
        sys.argv = argv


def cli_main(capsys, *args):
    """``sadp-mf ARGS...`` in this process (no interpreter start): (exit code, stdout, stderr)."""
    code = _exit_code(args)
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def cli_run(*args):
    """``cli_main`` without capsys (a module-scoped fixture has none): the output captured here."""
    import contextlib
    import io

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = _exit_code(args)
    return code, out.getvalue(), err.getvalue()


@pytest.fixture(scope="session")
def smoke_run(tmp_path_factory):
    """``sadp-mf run smoke.yaml --out DIR`` in this process, once for the session: (DIR, what it printed). The
    tests only read it (verify adds its kernel's cache file)."""
    out = tmp_path_factory.mktemp("smoke_run") / "run"
    code, stdout, err = cli_run("run", SMOKE, "--out", out)
    assert code == 0, err
    return out, stdout


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


@pytest.fixture
def smoke_cfg():
    return load_config(SMOKE)


def smoke_learner(overrides):
    """An initialised SADP learner on a fresh smoke buffer, with config overrides."""
    from sadp_mf.data.collect import collect
    from sadp_mf.plants.auv import make_plant
    from sadp_mf.run import make_dynamics
    from sadp_mf.sadp.algorithm import SADP

    cfg = load_config(SMOKE, overrides)
    data = collect(make_plant(cfg), cfg.data, np.random.default_rng(0), problem=cfg.problem)
    dyn, _ = make_dynamics(cfg, data, torch.Generator().manual_seed(0))
    sadp = SADP(cfg, data, dynamics=dyn)
    sadp.initialise()
    return sadp
