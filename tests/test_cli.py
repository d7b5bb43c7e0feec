"""Smoke runs of the CLI entry points; user mistakes exit 2 with one line and no traceback.

One test runs the installed ``sadp-mf`` script in a process of its own (``python -m sadp_mf.cli`` runs in the
kill -9 and SIGTERM tests); the others call the CLI in this process (``cli_main``): the same exit codes and output
without an interpreter start each, and an exception that escapes it (a traceback in a process) fails the test."""

import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from sadp_mf.plants.auv_model import eq67

from .conftest import SMOKE, cli_main


def _installed_script() -> str:
    """The ``sadp-mf`` console script of this interpreter's environment (pip install -e . puts it there)."""
    found = shutil.which("sadp-mf", path=str(Path(sys.executable).parent)) or shutil.which("sadp-mf")
    assert found, f"no sadp-mf script beside {sys.executable} or on PATH: install the package (pip install -e .)"
    return found


@pytest.mark.slow  # a CLI subprocess
def test_collect_and_info(capsys, tmp_path):
    out = tmp_path / "d.h5"
    cmd = [_installed_script(), "collect", SMOKE, "--out", out, "--transitions", 500, "--seed", 3]
    res = subprocess.run(list(map(str, cmd)), capture_output=True, text=True, timeout=300)
    assert res.returncode == 0 and f"wrote 500 transitions to {out}" in res.stdout, res.stderr
    with h5py.File(out) as f:
        assert f["x"].shape == (500, 2) and f.attrs["seed"] == 3
        err = np.abs(eq67(f["x"][...], f["u"][...], f["w"][...]) - f["x_next"][...])
        assert err[:, 0].max() < 5e-3 and err[:, 1].max() < 2e-3
    assert (tmp_path / "d.config.yaml").is_file()
    code, stdout, err = cli_main(capsys, "info", out)
    assert code == 0 and "transitions  500" in stdout, err


def test_collect_refuses_to_overwrite(capsys, tmp_path):
    out = tmp_path / "d.h5"
    assert cli_main(capsys, "collect", SMOKE, "--out", out, "--transitions", 20)[0] == 0
    before = out.read_bytes()
    code, _, err = cli_main(capsys, "collect", SMOKE, "--out", out, "--transitions", 20)
    assert code == 2
    assert err.strip().count("\n") == 0 and "--force" in err and "Traceback" not in err
    assert out.read_bytes() == before
    assert cli_main(capsys, "collect", SMOKE, "--out", out, "--transitions", 20, "--force", "--seed", 1)[0] == 0
    assert out.read_bytes() != before


def test_user_mistakes_exit_2_with_one_line(capsys, tmp_path):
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
        ("bench", "--only", "pi_iteration_mc", "--set", "returns.continuation_steps=30"),  # >= N_c: the MC file's
        ("bench", "--only", "pi_iteration_montecarlo"),
    ]
    for args in cases:
        code, _, err = cli_main(capsys, *args)
        assert code == 2, (args, err)
        lines = [ln for ln in err.splitlines() if ln.startswith("sadp-mf: error:")]
        assert len(lines) == 1 and "Traceback" not in err, err
    assert not (tmp_path / "x.h5").exists()


def test_the_benchmarks_cases_load_from_the_experiment_files():
    # each PI-iteration case is an experiment file with the case's overrides: a file's model-free-only key must not
    # break the model-based case of the same settings (it did, silently, until the benchmark was run)
    from sadp_mf.bench import pi_iteration_configs, pi_iteration_mc_configs

    cases = pi_iteration_configs(2)
    assert cases["same_settings/model_based"].mode == "model_based"
    assert cases["same_settings/model_free"].constraint.slope_weight > 0  # the file's, untouched
    mc = pi_iteration_mc_configs(2)
    assert mc["monte_carlo"].training.constraint_worker and not mc["monte_carlo_in_process"].training.constraint_worker


def test_run_refuses_a_buffer_of_another_plant(capsys, tmp_path):
    # D_M collected on a plant with scaled damping is not data of the nominal plant: refused, exit 2, one line
    buf = tmp_path / "other.h5"
    sets = ("--set", "plant.overrides.damping_scale=0.7")
    code, _, err = cli_main(capsys, "collect", SMOKE, "--out", buf, "--transitions", 200, *sets)
    assert code == 0, err
    code, _, err = cli_main(capsys, "run", SMOKE, "--out", tmp_path / "run", "--set", f"data.buffer={buf}")
    assert code == 2, err
    assert "plant_xml_digest" in err and err.strip().count("\n") == 0
    assert "Traceback" not in err
