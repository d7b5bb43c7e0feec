"""``sadp-mf compare`` on tiny configs: smoke.yaml (trained) and an MPC copy of it; files, rows, user mistakes."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from sadp_mf.compare import ROW_KEYS, is_mpc

from .conftest import SMOKE, cli_main, cli_run

FILES = ("compare.json", "compare.md", "robustness.md", "table2.md", "manifest.json", "latency.npz")
FIGURES = ("fig3.png", "fig4.png", "fig5.png", "fig6.png", "fig7.png")


def _mpc_yaml(directory: Path) -> Path:
    raw = yaml.safe_load(SMOKE.read_text())
    raw.update({"name": "smoke_mpc", "mpc": {"horizon": 15}, "eval_steps": 15})  # an NLP per step: few steps
    path = directory / "smoke_mpc.yaml"
    path.write_text(yaml.safe_dump(raw))
    return path


@pytest.fixture(scope="module")
def compared(tmp_path_factory) -> tuple[Path, Path, tuple[int, str, str]]:
    """``sadp-mf compare smoke.yaml smoke_mpc.yaml`` in this process: (DIR, the MPC config, (exit code, stdout,
    stderr))."""
    tmp = tmp_path_factory.mktemp("compare")
    mpc = _mpc_yaml(tmp)
    out = tmp / "out"
    return out, mpc, cli_run("compare", SMOKE, mpc, "--out", out)


@pytest.mark.slow  # trains smoke runs
def test_compare_writes_rows_tables_and_figures(compared):
    out, _, (code, stdout, err) = compared
    assert code == 0, err
    assert "| smoke_mpc | mpc |" in stdout and f"wrote 2 rows to {out}" in stdout
    rows = json.loads((out / "compare.json").read_text())["rows"]
    assert [r["config"] for r in rows] == ["smoke", "smoke_mpc"]
    for r in rows:
        assert tuple(r) == ROW_KEYS
        assert r["latency_us_median"] > 0 and r["latency_us_p99"] >= r["latency_us_median"]
    sadp, mpc = rows
    assert sadp["train_seconds"] > 0 and sadp["seconds_per_pi_iteration"] > 0
    assert sadp["plant_transitions"] == 2000 and sadp["plant_seconds"] > 0  # the smoke D_M, no episodes
    assert mpc["plant_transitions"] == 0
    assert mpc["mode"] == "mpc" and mpc["train_seconds"] is None and mpc["seconds_per_pi_iteration"] is None
    assert mpc["latency_us_median"] > sadp["latency_us_median"]  # an NLP per step vs a 2-16-1 network
    for name in FILES + FIGURES:
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    md = (out / "compare.md").read_text()
    assert "| smoke_mpc | mpc |" in md and "Reference optimum" in md and "gap" in md
    assert (out / "smoke" / "metrics.json").is_file()  # the trained run lives in DIR/<name>


@pytest.mark.slow  # trains smoke runs
def test_compare_reuses_a_run_directory(capsys, compared, tmp_path):
    out, _, (code, _, err) = compared
    assert code == 0, err
    again = tmp_path / "again"
    code, _, err = cli_main(capsys, "compare", SMOKE, "--out", again, "--reuse", out / "smoke")
    assert code == 0, err
    (row,) = json.loads((again / "compare.json").read_text())["rows"]
    (first,) = [r for r in json.loads((out / "compare.json").read_text())["rows"] if r["config"] == "smoke"]
    assert row["closed_loop_discounted"] == first["closed_loop_discounted"]
    assert not (again / "smoke").exists()  # nothing trained
    assert all((again / f).is_file() for f in FIGURES)  # fig7 without an MPC row: the SADP policy alone


@pytest.mark.slow  # trains smoke runs
def test_compare_user_mistakes_exit_2_with_one_line(capsys, compared, tmp_path):
    out, mpc, _ = compared
    bad = tmp_path / "not_a_run"
    bad.mkdir()
    half = tmp_path / "half"
    half.mkdir()
    (half / "config.yaml").write_text((out / "smoke" / "config.yaml").read_text())  # no metrics.json
    cases = [
        ("compare", SMOKE, "--out", tmp_path / "o1", "--reuse", bad),
        ("compare", SMOKE, "--out", tmp_path / "o2", "--reuse", half),
        ("compare", SMOKE, "--out", tmp_path / "o3", "--reuse", tmp_path / "missing"),
        ("compare", tmp_path / "missing.yaml", "--out", tmp_path / "o4"),
        ("compare", SMOKE, SMOKE, "--out", tmp_path / "o5"),
        ("compare", SMOKE, "--out", out),  # non-empty without --force
    ]
    for args in cases:
        code, _, err = cli_main(capsys, *args)
        assert code == 2, (args, err)
        assert err.startswith("sadp-mf: error: ") and err.strip().count("\n") == 0, err
        assert "Traceback" not in err
    assert not any((tmp_path / f"o{k}").exists() for k in range(1, 6))
    assert "--force" in cli_main(capsys, "compare", SMOKE, "--out", out)[2]


def test_mpc_rule():
    from sadp_mf.config import load_config

    root = SMOKE.parent
    assert is_mpc(load_config(root / "auv_mpc.yaml"), root / "auv_mpc.yaml")
    assert not is_mpc(load_config(SMOKE), SMOKE)
    assert not is_mpc(load_config(root / "auv_adhdp.yaml"), root / "auv_adhdp.yaml")


def test_fig3_highlights_the_returned_iterate(tmp_path):
    """fig3's black curve is the iterate the run returned (metrics.json selected_iteration), else the last."""
    from sadp_mf.figures import returned_index

    its = [0, 1, 2, 3]
    assert returned_index(tmp_path, its) == 3  # no metrics.json
    (tmp_path / "metrics.json").write_text(json.dumps({"selected_iteration": 2}))
    assert returned_index(tmp_path, its) == 2
    (tmp_path / "metrics.json").write_text(json.dumps({"selected_iteration": 7}))  # not among the saved iterates
    assert returned_index(tmp_path, its) == 3
