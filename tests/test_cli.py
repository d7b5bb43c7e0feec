"""Smoke runs of the CLI entry points; user mistakes exit 2 with one line and no traceback."""

import subprocess
import sys

import h5py
import numpy as np
import pytest

from sadp_mf.plants.auv_model import eq67

from .conftest import SMOKE


def _cli(*args, cwd=None):
    return subprocess.run(
        [sys.executable, "-m", "sadp_mf.cli", *map(str, args)],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=300,
    )


@pytest.mark.slow  # CLI subprocesses
def test_collect_and_info(tmp_path):
    out = tmp_path / "d.h5"
    res = _cli("collect", SMOKE, "--out", out, "--transitions", 500, "--seed", 3)
    assert res.returncode == 0, res.stderr
    with h5py.File(out) as f:
        assert f["x"].shape == (500, 2) and f.attrs["seed"] == 3
        err = np.abs(eq67(f["x"][...], f["u"][...], f["w"][...]) - f["x_next"][...])
        assert err[:, 0].max() < 5e-3 and err[:, 1].max() < 2e-3
    assert (tmp_path / "d.config.yaml").is_file()
    res = _cli("info", out)
    assert res.returncode == 0 and "transitions  500" in res.stdout


@pytest.mark.slow  # CLI subprocesses
def test_collect_refuses_to_overwrite(tmp_path):
    out = tmp_path / "d.h5"
    assert _cli("collect", SMOKE, "--out", out, "--transitions", 20).returncode == 0
    before = out.read_bytes()
    res = _cli("collect", SMOKE, "--out", out, "--transitions", 20)
    assert res.returncode == 2
    assert res.stderr.strip().count("\n") == 0 and "--force" in res.stderr and "Traceback" not in res.stderr
    assert out.read_bytes() == before
    assert _cli("collect", SMOKE, "--out", out, "--transitions", 20, "--force", "--seed", 1).returncode == 0


@pytest.mark.slow  # CLI subprocesses
def test_user_mistakes_exit_2_with_one_line(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("problem:\n  gamma: 2\n")
    (tmp_path / "junk.h5").write_bytes(b"junk")
    cases = [
        ("collect", bad, "--out", tmp_path / "x.h5"),
        ("collect", SMOKE, "--out", tmp_path / "x.h5", "--set", "nope=1"),
        ("info", tmp_path / "junk.h5"),
        ("info", tmp_path / "missing.h5"),
        ("bench", "--only", "pi_iteration", "--set", "mode=model_based"),  # each case's mode is the benchmark's
        ("bench", "--only", "pi_iteration", "--set", "constraint.nope=1"),
        ("bench", "--only", "latency", "--set", "constraint.steps=2"),  # --set is the PI-iteration benchmark's
    ]
    for args in cases:
        res = _cli(*args)
        assert res.returncode == 2, (args, res.stderr)
        lines = [ln for ln in res.stderr.splitlines() if ln.startswith("sadp-mf: error:")]
        assert len(lines) == 1 and "Traceback" not in res.stderr, res.stderr


@pytest.mark.slow  # trains a smoke run
def test_run_refuses_a_buffer_of_another_plant(tmp_path):
    # D_M collected on a plant with scaled damping is not data of the nominal plant: refused, exit 2, one line
    buf = tmp_path / "other.h5"
    res = _cli("collect", SMOKE, "--out", buf, "--transitions", 200, "--set", "plant.overrides.damping_scale=0.7")
    assert res.returncode == 0, res.stderr
    res = _cli("run", SMOKE, "--out", tmp_path / "run", "--set", f"data.buffer={buf}")
    assert res.returncode == 2, res.stderr
    assert "plant_xml_digest" in res.stderr and res.stderr.strip().count("\n") == 0
    assert "Traceback" not in res.stderr
