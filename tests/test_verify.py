"""The robust viability kernel (sadp_mf.viability) and the closed-loop Monte-Carlo check ``sadp-mf verify``."""

import json

import numpy as np
import pytest

from sadp_mf.config import load_config
from sadp_mf.errors import UserError
from sadp_mf.plants.auv import make_plant
from sadp_mf.verify import clopper_pearson_upper, verify_run
from sadp_mf.viability import monotonicity_gap, viable_kernel

from .conftest import SMOKE, cli_main

BOX = 0.348
U_BAR = 0.79
GRID = 241  # r nodes in the tests (the default 1201 is ~5x slower and 1 % larger in area)
KEYS = {
    "states",
    "violations",
    "violation_rate",
    "violation_rate_upper95",
    "max_abs_psi",
    "mean_cost",
    "failing_states",
    "disturbance",
    "steps",
    "seed",
    "viable_fraction",
    "kernel",
}


@pytest.fixture(scope="module")
def cfg():
    return load_config(SMOKE)


@pytest.fixture(scope="module")
def kernel(cfg):
    return viable_kernel(cfg, 0.05, GRID)


@pytest.fixture(scope="module")
def run_dir(smoke_run):
    return smoke_run[0]  # a finished smoke run, shared with test_sadp


def _braking_excursion(cfg, r: np.ndarray, amplitude: float, steps: int = 60) -> np.ndarray:
    """Largest psi - psi_0 from (0, r) under full opposite rudder and the worst constant disturbance, (B,)."""
    plant = make_plant(cfg, threads=1)
    x = plant.reset(np.stack([np.zeros_like(r), r], axis=1))
    top = np.zeros_like(r)
    for _ in range(steps):
        x = plant.step(np.full((len(r), 1), -U_BAR), np.full((len(r), 1), amplitude))
        top = np.maximum(top, x[:, 0])
    plant.close()
    return top


def test_kernel_keeps_x0_and_excludes_a_lost_state(cfg, kernel):
    nominal = viable_kernel(cfg, 0.0, GRID)
    for k in (nominal, kernel):
        assert k.contains(np.array([[0.3, -0.3], [-0.3, 0.3], [0.0, 0.0]])).all()
        assert not k.contains(np.array([[0.34, 0.34], [-0.34, -0.34], [0.0, 0.36], [0.35, 0.0]])).any()
    assert 0.70 < kernel.viable_fraction < nominal.viable_fraction < 0.77


def test_kernel_matches_the_braking_curve(cfg, kernel):
    # the box is kept from (psi, r > 0) iff full opposite rudder against w = +A stops psi before the bound
    r = np.array([0.05, 0.15, 0.25, 0.33])
    exact = BOX - _braking_excursion(cfg, r, 0.05)
    lo, hi = kernel.psi_interval(r)
    assert np.all(hi <= exact + 1e-6), (hi, exact)  # conservative
    assert np.all(hi >= exact - 0.035), (hi, exact)  # and close (within 0.006 at the default 1201 nodes)
    assert np.all(lo == -BOX)  # moving away from the lower bound at full authority
    assert not kernel.contains(np.stack([exact + 1e-3, r], axis=1)).any()


def test_extremes_suffice_and_sampling(cfg, kernel):
    assert monotonicity_gap(cfg, 0.05, n=128) == 0.0  # next states are monotone in w: the rectangle holds them
    x = kernel.sample(20_000, np.random.default_rng(0))
    assert x.shape == (20_000, 2) and kernel.contains(x).all()
    u = np.random.default_rng(1).uniform(-BOX, BOX, size=(100_000, 2))
    assert abs(kernel.contains(u).mean() - kernel.viable_fraction) < 0.01


def test_kernel_intersection_with_eq67(cfg, kernel):
    model = viable_kernel(cfg, 0.05, GRID, dynamics="eq67")
    both = kernel.intersect(model)
    x = np.random.default_rng(2).uniform(-BOX, BOX, size=(50_000, 2))
    assert np.array_equal(both.contains(x), kernel.contains(x) & model.contains(x))
    assert 0 < both.viable_fraction <= min(kernel.viable_fraction, model.viable_fraction)
    assert abs(both.contains(x).mean() - both.viable_fraction) < 0.01
    s = both.sample(5000, np.random.default_rng(3))
    assert kernel.contains(s).all() and model.contains(s).all()
    assert "MuJoCo plant and eq. (67)" in both.describe()
    with pytest.raises(ValueError, match="cannot be intersected"):
        kernel.intersect(viable_kernel(cfg, 0.02, GRID))


def test_kernel_cache(cfg, kernel, tmp_path):
    a = viable_kernel(cfg, 0.05, GRID, cache_dir=tmp_path)
    b = viable_kernel(cfg, 0.05, GRID, cache_dir=tmp_path)
    assert not a.cached and b.cached and len(list(tmp_path.glob("viability-*.npz"))) == 1
    assert np.array_equal(a.lower, b.lower) and np.array_equal(b.upper, kernel.upper)
    c = viable_kernel(cfg, 0.02, GRID, cache_dir=tmp_path)  # another amplitude is another key
    assert not c.cached and len(list(tmp_path.glob("viability-*.npz"))) == 2


def test_clopper_pearson_upper_bound():
    for n in (1, 10, 200, 1000):
        assert clopper_pearson_upper(0, n) == pytest.approx(1 - 0.05 ** (1 / n), rel=1e-10)
        ks = [clopper_pearson_upper(k, n) for k in range(min(n, 30) + 1)]
        assert all(b > a for a, b in zip(ks, ks[1:], strict=False)) and ks[0] > 0
        assert all(u >= k / n for k, u in enumerate(ks))
    assert clopper_pearson_upper(5, 100) > clopper_pearson_upper(5, 1000)
    assert clopper_pearson_upper(7, 7) == 1.0


@pytest.mark.slow  # trains a smoke run
def test_verify_run_reports_consistent_numbers(run_dir, cfg):
    rep = verify_run(run_dir, 64, "uniform:0.05", 60, 3, grid=GRID)
    assert set(rep) == KEYS
    n, k = rep["states"], rep["violations"]
    assert n == 64 and 0 <= k <= n and rep["steps"] == 60 and rep["seed"] == 3
    assert rep["violation_rate"] == k / n
    assert rep["violation_rate_upper95"] == pytest.approx(clopper_pearson_upper(k, n))
    assert rep["violation_rate_upper95"] >= rep["violation_rate"]
    assert len(rep["failing_states"]) == min(k, 50)
    kern = viable_kernel(cfg, 0.05, GRID)
    if k:
        assert kern.contains(np.array(rep["failing_states"])).all()
    else:
        assert rep["max_abs_psi"] <= BOX + 1e-9
    assert np.isfinite(rep["mean_cost"]) and rep["mean_cost"] > 0
    assert rep["disturbance"] == "uniform:0.05" and rep["viable_fraction"] == pytest.approx(kern.viable_fraction)
    assert "viability kernel" in rep["kernel"] and "\n" not in rep["kernel"]
    assert list(run_dir.glob("viability-*.npz"))  # cached in the run directory
    assert verify_run(run_dir, 64, "uniform:0.05", 60, 3, grid=GRID) == rep  # reproducible
    gauss = verify_run(run_dir, 8, "gauss:0.0001", 5, 0, grid=GRID)
    assert "3 standard deviations" in gauss["kernel"]


@pytest.mark.slow  # trains a smoke run
def test_verify_run_on_the_model_based_learners_kernel(run_dir, cfg, kernel, tmp_path):
    mb = tmp_path / "mb"  # a model-based run directory: verify reads only the config and the policy
    mb.mkdir()
    (mb / "config.yaml").write_text((run_dir / "config.yaml").read_text().replace("model_free", "model_based"))
    (mb / "policy.safetensors").write_bytes((run_dir / "policy.safetensors").read_bytes())
    rep = verify_run(mb, 32, "uniform:0.05", 20, 0, grid=GRID, kernel="model")
    both = kernel.intersect(viable_kernel(cfg, 0.05, GRID, dynamics="eq67"))
    assert rep["viable_fraction"] == pytest.approx(both.viable_fraction)
    assert both.viable_fraction < kernel.viable_fraction
    assert "eq. (67)" in rep["kernel"] and rep["states"] == 32
    with pytest.raises(UserError, match="--kernel model: only for a model-based run"):
        verify_run(run_dir, 8, "none", 5, 0, grid=GRID, kernel="model")
    with pytest.raises(UserError, match="--kernel 'eq67'"):
        verify_run(mb, 8, "none", 5, 0, grid=GRID, kernel="eq67")


@pytest.mark.slow  # trains a smoke run
def test_verify_run_refuses_user_mistakes(run_dir, tmp_path):
    (tmp_path / "config.yaml").write_text((run_dir / "config.yaml").read_text())  # a config but no policy
    for args, match in (
        ((run_dir, 0, "none", 10, 0), "--states"),
        ((run_dir, 5, "none", 0, 0), "--steps"),
        ((run_dir, 5, "none", 10, -1), "--seed"),
        ((run_dir, 5, "gauss", 10, 0), "--disturbance"),
        ((tmp_path / "missing", 5, "none", 10, 0), "not found"),
        ((tmp_path, 5, "none", 10, 0), "policy"),
    ):
        with pytest.raises(UserError, match=match):
            verify_run(*args, grid=GRID)
    with pytest.raises(UserError, match="--optimality -1"):
        verify_run(run_dir, 5, "none", 10, 0, grid=GRID, optimality=-1)
    for bad, match in (("../config.yaml", "not a file in"), ("nothing.safetensors", "not a file in")):
        with pytest.raises(UserError, match=match):
            verify_run(run_dir, 5, "none", 10, 0, grid=GRID, policy_file=bad)
    with pytest.raises(UserError, match="a disturbance policy, not the controller"):
        verify_run(run_dir, 5, "none", 10, 0, grid=GRID, policy_file="disturbance.safetensors")
    rep = verify_run(run_dir, 5, "none", 10, 0, grid=GRID, policy_file="iterates/policy_000.safetensors")
    assert rep["states"] == 5  # an iterate of the run, by its path inside the run directory


@pytest.mark.slow  # trains a smoke run
def test_verify_cli(capsys, run_dir, tmp_path):
    code, out, err = cli_main(
        capsys, "verify", run_dir, "--states", 16, "--steps", 10, "--disturbance", "worst", "--seed", 1
    )
    assert code == 0, err
    rep = json.loads(out)
    assert set(rep) == KEYS and rep["states"] == 16 and rep["disturbance"] == "worst"
    for args in (
        (run_dir, "--disturbance", "wind:3"),
        (tmp_path / "missing",),
        (tmp_path,),  # exists, but is not a run directory
        (run_dir, "--states", 0),
        (run_dir, "--kernel", "model"),  # a model-free run
    ):
        code, _, err = cli_main(capsys, "verify", *args)
        assert code == 2, (args, err)
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("sadp-mf: error:"), err


def test_a_run_directory_of_an_earlier_version_still_loads(tmp_path):
    # keys that no longer exist (the refinement from x0, the PIM's share on x0's path) are ignored in a run's
    # config.yaml, which is only read to verify its policy; an unknown key that never existed is still an error
    import yaml

    from sadp_mf.verify import RETIRED_KEYS, load_run_config

    raw = yaml.safe_load(SMOKE.read_text())
    raw["pim"] = {**raw.get("pim", {}), "initial_share": 0.5, "initial_horizon": 100}
    raw["refine"] = {"proximal": 1.0, "lr": 0.01}
    (tmp_path / "config.yaml").write_text(yaml.safe_dump(raw))
    cfg = load_run_config(tmp_path)
    assert cfg.pim.disturbance_steps == 5 and set(RETIRED_KEYS["pim"]) == {"initial_share", "initial_horizon"}
    raw["pim"]["never_a_key"] = 1
    (tmp_path / "config.yaml").write_text(yaml.safe_dump(raw))
    with pytest.raises(UserError, match="never_a_key"):
        load_run_config(tmp_path)
