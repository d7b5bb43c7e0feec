"""sadp-mf export: the C and ONNX exports reproduce load_policy (policies built from random actors, no training)."""

import re
import shutil
import subprocess

import numpy as np
import pytest
import torch

from sadp_mf.config import Config, config_digest, write_resolved
from sadp_mf.errors import UserError
from sadp_mf.export import (
    CPolicy,
    box_states,
    c_compiler,
    compile_c,
    export_policy,
    onnx_session,
    read_source,
)
from sadp_mf.nets import Actor
from sadp_mf.policy import POLICY_FILE, load_policy, save_module

from .conftest import cli_main

CASES = {  # name: (hidden widths, activation)
    "relu-64-64": ([64, 64], "relu"),
    "tanh-64-64": ([64, 64], "tanh"),
    "elu-16": ([16], "elu"),
    "softplus-16-8": ([16, 8], "softplus"),
    "linear": ([], "relu"),  # no hidden layer: u = bound tanh(W x + b)
}
needs_cc = pytest.mark.skipif(c_compiler() is None, reason="no C compiler (cc, gcc or clang) on this machine")


def _has_onnx() -> bool:
    try:
        import onnxruntime  # noqa: F401
        import onnxscript  # noqa: F401
    except ImportError:
        return False
    return True


needs_onnx = pytest.mark.skipif(not _has_onnx(), reason="the [onnx] extra (onnxruntime, onnxscript) is not installed")


def _make_run(directory, hidden, activation, seed=0):
    """A run directory as export reads it: a random actor saved by the library, and a resolved config."""
    torch.manual_seed(seed)
    actor = Actor(torch.tensor([0.348, 0.348]), torch.tensor([0.79]), hidden, activation).double()
    with torch.no_grad():  # larger weights than the initialisation: the outputs reach tanh's saturation
        for p in actor.net.parameters():
            p.mul_(3.0)
    directory.mkdir(parents=True)
    save_module(actor, directory / POLICY_FILE, "actor")
    write_resolved(Config(), directory)
    return directory


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    return {name: _make_run(root / name, h, a) for name, (h, a) in CASES.items()}


@pytest.fixture(scope="module")
def states(runs):
    """10,000 states in the box and 1,000 in three times the box (saturation, extrapolation)."""
    src = read_source(runs["relu-64-64"])
    return box_states(src, 10_000), 3.0 * box_states(src, 1_000, seed=1)


@needs_cc
@pytest.mark.parametrize("name", list(CASES))
def test_c_export_agrees_with_load_policy(runs, states, name, tmp_path):
    paths = export_policy(runs[name], "c", tmp_path / "sadp_policy.c")["files"]
    assert [p.rsplit("/", 1)[1] for p in paths] == ["sadp_policy.c", "sadp_policy.h"]
    warnings = ("-std=c99", "-Wall", "-Wextra", "-pedantic", "-Werror")  # it compiles cleanly
    lib = compile_c([tmp_path / "sadp_policy.c"], tmp_path / "libpolicy.so", flags=("-O2", *warnings), shared=True)
    policy = load_policy(runs[name])
    inside, wide = states
    for x in (inside, wide):
        ref = policy(x)
        assert np.ptp(ref) > 0.1  # a policy that does something
        u64 = CPolicy(lib, 2, 1, "double")(x)
        u32 = CPolicy(lib, 2, 1, "float")(x)
        assert np.max(np.abs(u64 - ref)) <= 1e-12
        assert np.max(np.abs(u32 - ref)) <= 1e-5
        assert np.all(np.abs(u64) <= policy.bound)  # the bound is applied inside
    one = CPolicy(lib, 2, 1, "double")
    for x in inside[:20]:  # the batch-1 path of the deployed policy too
        assert np.max(np.abs(one.one(x) - policy(x[None])[0])) <= 1e-12
    assert abs(one.one(np.zeros(2))[0]) <= 1e-15  # u(0) = 0: the centring is folded in
    bad = np.array([[np.nan, 0.1], [0.1, np.nan]])  # a NaN state gives NaN in C (no checks there, no allocation)
    with np.errstate(invalid="ignore"):
        assert np.all(np.isnan(one(bad)))
    with pytest.raises(ValueError, match="finite"):  # where load_policy's callable refuses it
        policy(bad)


def test_c_files_carry_digest_and_conventions_and_allocate_nothing(runs, tmp_path):
    run = runs["relu-64-64"]
    export_policy(run, "c", tmp_path / "ctl.c")
    header, source = (tmp_path / "ctl.h").read_text(), (tmp_path / "ctl.c").read_text()
    from sadp_mf.verify import load_run_config

    digest = config_digest(load_run_config(run))
    assert f'#define SADP_POLICY_CONFIG_DIGEST "{digest}"' in header and f"config_digest: {digest}" in source
    assert "void sadp_policy(const double x[2], double u[1]);" in header
    assert "void sadp_policy_f(const float x[2], float u[1]);" in header
    assert "x[0] = psi" in header and "|u[0]| <= 0.79" in header and "2-64-64-1, hidden activation relu" in header
    assert '#include "ctl.h"' in source and re.findall(r"#include <(\w+)\.h>", source) == ["math"]
    assert not re.search(r"\b(malloc|calloc|realloc|free|printf|fopen)\s*\(", source)
    # every file-scope variable is a constant array (no state between calls)
    statics = re.findall(r"^static (\w+ \w+)", source, re.M)
    assert statics and all(s.startswith("const ") for s in statics)
    assert len(re.findall(r"^static const double ", source, re.M)) == 7  # W0-2, B0-2, BOUND
    assert len(re.findall(r"^static const float ", source, re.M)) == 7
    cxx = shutil.which("c++") or shutil.which("g++") or shutil.which("clang++")
    if cxx:  # the same files compile as C++ (a C++ control loop includes them as they are)
        cmd = [cxx, "-x", "c++", "-std=c++11", "-Wall", "-Wextra", "-pedantic", "-Werror", "-fsyntax-only"]
        res = subprocess.run([*cmd, str(tmp_path / "ctl.c")], capture_output=True, text=True)
        assert res.returncode == 0, res.stderr


def test_export_user_mistakes(runs, tmp_path):
    run = runs["tanh-64-64"]
    out = tmp_path / "p.c"
    export_policy(run, "c", out)
    before = out.read_text()
    with pytest.raises(UserError, match="--force"):
        export_policy(run, "c", out)
    with pytest.raises(UserError, match="--force"):  # the header alone exists
        out.unlink()
        export_policy(run, "c", out)
    export_policy(runs["relu-64-64"], "c", out, force=True)
    assert out.read_text() != before
    with pytest.raises(UserError, match="NAME.c"):
        export_policy(run, "c", tmp_path / "p.h")
    with pytest.raises(UserError, match="NAME.onnx"):
        export_policy(run, "onnx", tmp_path / "p.c")
    with pytest.raises(UserError, match="expected one of c, onnx"):
        export_policy(run, "tflite", tmp_path / "p.tflite")
    with pytest.raises(UserError, match="not found"):
        export_policy(tmp_path / "missing", "c", tmp_path / "q.c")
    bare = tmp_path / "bare"
    bare.mkdir()
    (bare / POLICY_FILE).write_bytes((run / POLICY_FILE).read_bytes())
    with pytest.raises(UserError, match="config.yaml"):  # the digest needs the run's config
        export_policy(bare, "c", tmp_path / "q.c")


def test_cli_export_writes_once_and_refuses_to_overwrite(capsys, runs, tmp_path):
    out = tmp_path / "c" / "policy.c"
    args = ("export", runs["elu-16"], "--format", "c", "--out", out)
    code, stdout, err = cli_main(capsys, *args)
    assert code == 0, err
    assert out.is_file() and out.with_suffix(".h").is_file() and "wrote" in stdout
    before = out.read_bytes()
    code, _, err = cli_main(capsys, *args)
    assert code == 2 and "Traceback" not in err
    assert err.strip().count("\n") == 0 and err.startswith("sadp-mf: error: ")
    assert out.read_bytes() == before


@needs_onnx
@pytest.mark.parametrize(
    "name",
    [
        "relu-64-64",
        pytest.param("elu-16", marks=pytest.mark.slow),
        pytest.param("softplus-16-8", marks=pytest.mark.slow),
    ],
)  # elu, softplus: rewritten (in the whole suite; the fast subset keeps one)
def test_onnx_export_agrees_with_load_policy(runs, states, name, tmp_path):
    import onnx

    summary = export_policy(runs[name], "onnx", tmp_path / "policy.onnx")
    assert summary["onnxruntime_max_abs_error"] <= 1e-6  # checked at export
    model = onnx.load(str(tmp_path / "policy.onnx"))
    onnx.checker.check_model(model)
    meta = {p.key: p.value for p in model.metadata_props}
    assert meta["config_digest"] == summary["config_digest"] == config_digest(Config())
    assert "x[0] = psi" in meta["input"] and "rudder angle" in meta["output"]
    session = onnx_session(tmp_path / "policy.onnx")
    assert [i.name for i in session.get_inputs()] == ["x"] and [o.name for o in session.get_outputs()] == ["u"]
    policy = load_policy(runs[name])
    for x in states:
        u = session.run(["u"], {"x": x})[0]
        assert u.shape == (x.shape[0], 1) and u.dtype == np.float64
        assert np.max(np.abs(u - policy(x))) <= 1e-6
    assert session.run(["u"], {"x": states[0][:1]})[0].shape == (1, 1)  # batch 1


def test_deployed_policy_layers_are_read_only_views(runs):
    policy = load_policy(runs["relu-64-64"])
    (W0, b0), *_ = policy.layers
    assert W0.shape == (2, 64) and b0.shape == (64,)
    with pytest.raises(ValueError):
        W0[0, 0] = 1.0


@needs_cc
@pytest.mark.slow  # compiles the C export (the fast subset keeps the other C tests)
def test_bench_latency_table_side_by_side():
    from sadp_mf.bench import bench_latency
    from sadp_mf.config import MPCConfig, NetworksConfig

    cfg = Config(networks=NetworksConfig(actor=[16]), mpc=MPCConfig(horizon=10))
    out = bench_latency(cfg, calls=200, mpc_steps=5, c_calls=2000, c_repeats=3)
    cases = {"c_loop", "c_loop_native", "c_ctypes", "numpy", "mpc_ipopt", "mpc_rti", "mpc_rti_in_solver"}
    assert cases <= set(out["us_median"]) and set(out["us_median"]) == set(out["ratio_to_c_loop"])
    assert ("onnxruntime" in out["us_median"]) == _has_onnx()
    assert all(v > 0 for v in out["us_median"].values()) and out["ratio_to_c_loop"]["c_loop"] == 1.0
    assert out["sadp_policy"] == "2-16-1" and out["c_flags"]["c_loop"] == "-O2"
    # an NLP per step against a 2-16-1 network in a C loop: orders of magnitude, whatever the machine's load
    assert out["ratio_mpc_rti_over_c_loop"] > 10
    for solver in ("ipopt", "rti"):  # the solver's own time is part of the call's
        assert out["us_median"][f"mpc_{solver}_in_solver"] < out["us_median"][f"mpc_{solver}"]
