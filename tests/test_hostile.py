"""Hostile but realistic inputs and faults (issue 24): every expected failure is one clear line (a UserError /
exit 2, a ValueError from the deployed policy), never a traceback, a silent wrong result or a user file touched."""

import re

import numpy as np
import pytest

from sadp_mf.config import MAX_CONFIG_BYTES, check_trainable, load_config, min_transitions
from sadp_mf.errors import UserError

from .conftest import SMOKE, cli_main

# ------------------------------------------------------------------------------------------------------------
# the config boundary


@pytest.mark.parametrize(
    "override, key, what",
    [
        ("pim.delta=.inf", "pim.delta", "finite"),  # was a ZeroDivisionError
        ("problem.Q=[.inf,1]", "problem.Q.0", "finite"),
        ("problem.x0=[.inf,0]", "problem.x0.0", "finite"),  # was exit 0 with "violations": 0 beside Infinity
        ("problem.x0=[.nan,0]", "problem.x0.0", "finite"),
        ("constraint.admission=-.inf", "constraint.admission", "finite"),
        ("refine.tolerance=.nan", "refine.tolerance", "finite"),
        ("data.transitions=true", "data.transitions", "boolean"),  # was read as 1
        ("problem.gamma=true", "problem.gamma", "boolean"),  # was read as 1.0
        ("problem.Q=[true,1]", "problem.Q", "boolean"),
        ("networks.critic=[16,false]", "networks.critic", "boolean"),
        ("name=true", "name", "boolean"),
        ("training.constraint_worker=1", "training.constraint_worker", "true or false"),
        ("training.constraint_worker='yes'", "training.constraint_worker", "true or false"),
        ("seed=99999999999999999999999", "seed", "2**63"),
    ],
)
def test_non_finite_bool_and_out_of_domain_values_are_refused(override, key, what):
    with pytest.raises(UserError) as e:
        load_config(SMOKE, [override])
    msg = str(e.value)
    assert "smoke.yaml" in msg and key.split(".")[-1] in msg and what in msg and "\n" not in msg


def test_bools_and_nulls_still_load_where_they_are_meant():
    cfg = load_config(SMOKE, ["training.constraint_worker=true", "pev.n_p=null", "constraint.ratchet=false"])
    assert cfg.training.constraint_worker is True and cfg.pev.n_p is None and cfg.constraint.ratchet is False
    assert load_config(SMOKE, ["pev.eps=1e-7"]).pev.eps == 1e-7  # YAML 1.1 reads 1e-7 as text: still a number


def test_a_buffer_too_small_to_train_on_names_the_minimum():
    cfg = load_config(SMOKE, ["data.transitions=2"])
    assert min_transitions(cfg) == 10  # 2 * (2 + 1 + 1 + 1) unknowns of the linear identification
    with pytest.raises(UserError, match=r"data\.transitions: 2 transitions; a run needs at least 10"):
        check_trainable(cfg)
    check_trainable(load_config(SMOKE, ["data.transitions=10"]))


@pytest.mark.parametrize(
    "content, what",
    [
        (b"\x89HDF\r\n\x1a\n\0\0\0", "binary file"),
        ("problem:\n  gamma: 0.9 # caf\xe9\n".encode("latin-1"), "not UTF-8 text (byte 0xe9 at offset 27)"),
        (b"- 1\n- 2\n", "top level must be a mapping"),
        (b"a: " + b"[" * 5000 + b"]" * 5000 + b"\n", "nesting depth"),
        (b"a: !!python/object/apply:os.system ['echo hi']\n", "malformed YAML"),
    ],
)
def test_files_that_are_not_yaml_configs_are_refused_before_parsing(tmp_path, content, what):
    p = tmp_path / "c.yaml"
    p.write_bytes(content)
    with pytest.raises(UserError, match="c.yaml") as e:
        load_config(p)
    assert what in str(e.value)


def test_a_directory_or_a_huge_file_as_config(tmp_path):
    with pytest.raises(UserError, match="is a directory, not a config file"):
        load_config(tmp_path)
    big = tmp_path / "big.yaml"
    big.write_text("problem:\n  Q: [" + ", ".join(["0.5"] * (MAX_CONFIG_BYTES // 5)) + "]\n")
    with pytest.raises(UserError, match=f"a config is YAML text of at most {MAX_CONFIG_BYTES} bytes"):
        load_config(big)


def test_an_alias_bomb_gives_a_short_line(tmp_path):
    lines = ["a: &a [1,1,1,1,1,1,1,1,1,1]"]
    for prev, name in zip("abcdefg", "bcdefgh", strict=True):
        lines.append(f"{name}: &{name} [" + ",".join([f"*{prev}"] * 10) + "]")
    p = tmp_path / "bomb.yaml"
    p.write_text("\n".join([*lines, "problem: {Q: *h}", ""]))
    with pytest.raises(UserError) as e:
        load_config(p)
    assert len(str(e.value)) < 300


# ------------------------------------------------------------------------------------------------------------
# the CLI in this process (no interpreter start): exit code and stderr


_main = cli_main


def _one_error_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("sadp-mf: error: "), err
    return lines[0]


def test_check_validates_without_running(capsys, tmp_path):
    code, out, _ = _main(capsys, "check", SMOKE)
    assert code == 0 and "valid" in out
    code, _, err = _main(capsys, "check", SMOKE, "--set", "pim.delta=.inf")
    assert code == 2 and "pim.delta" in _one_error_line(err)
    code, _, err = _main(capsys, "check", SMOKE, "--set", "data.transitions=2")
    assert code == 2 and "at least 10" in _one_error_line(err)


def test_outputs_are_checked_before_any_work(capsys, tmp_path):
    afile = tmp_path / "afile"
    afile.write_text("user data\n")
    for args in (
        ("run", SMOKE, "--out", afile / "run"),  # a parent that is a file: was NotADirectoryError
        ("run", SMOKE, "--out", afile),
        ("collect", SMOKE, "--out", afile / "x.h5"),  # was a FileNotFoundError after the collection
    ):
        code, _, err = _main(capsys, *args)
        assert code == 2 and str(afile) in _one_error_line(err)
    assert afile.read_text() == "user data\n"


def test_collect_never_overwrites_its_input_config(capsys, tmp_path):
    cfg = tmp_path / "x.config.yaml"
    cfg.write_bytes(SMOKE.read_bytes())
    for force in ((), ("--force",)):
        code, _, err = _main(capsys, "collect", cfg, "--out", tmp_path / "x.h5", "--transitions", 20, *force)
        assert code == 2 and "is the input config" in _one_error_line(err)
        code, _, err = _main(capsys, "collect", cfg, "--out", cfg, "--transitions", 20, *force)
        assert code == 2 and "is the input config" in _one_error_line(err)
    assert cfg.read_bytes() == SMOKE.read_bytes() and not (tmp_path / "x.h5").exists()
    (tmp_path / "y.config.yaml").write_text("mine\n")  # a sidecar's name, not the input: only with --force
    code, _, err = _main(capsys, "collect", SMOKE, "--out", tmp_path / "y.h5", "--transitions", 20)
    assert code == 2 and "--force" in _one_error_line(err) and (tmp_path / "y.config.yaml").read_text() == "mine\n"


# ------------------------------------------------------------------------------------------------------------
# the run directory: a manifest, --force removes only its files, --resume with nothing yet


def _fake_run_dir(out, cfg):
    """A run directory as sadp-mf leaves it (every file of the manifest written), without training."""
    from sadp_mf.config import write_resolved
    from sadp_mf.run import _prepare_dir

    _prepare_dir(out, False, False, cfg)
    write_resolved(cfg, out)
    for name in ("log.csv", "metrics.json", "iterates/policy_000.safetensors", "iterates/policy_001.safetensors"):
        (out / name).parent.mkdir(exist_ok=True)
        (out / name).write_text("written by sadp-mf\n")


def test_force_removes_only_the_files_sadp_mf_wrote(tmp_path, smoke_cfg):
    from sadp_mf.run import _prepare_dir

    out = tmp_path / "run"
    _fake_run_dir(out, smoke_cfg)
    (out / "notes.txt").write_text("mine\n")
    (out / "iterates" / "mine.txt").write_text("mine\n")  # was removed with iterates/ by rmtree
    (out / ".checkpoint.pt.abc123.tmp").write_bytes(b"half")  # a kill -9 in the middle of a checkpoint
    _prepare_dir(out, True, False, smoke_cfg)
    assert (out / "notes.txt").read_text() == "mine\n" and (out / "iterates" / "mine.txt").read_text() == "mine\n"
    assert not (out / "log.csv").exists() and not (out / "iterates" / "policy_001.safetensors").exists()
    assert not (out / "config.yaml").exists() and not list(out.glob(".*.tmp"))


def test_force_refuses_to_overwrite_a_user_file_named_like_an_output(tmp_path, smoke_cfg):
    from sadp_mf.run import _prepare_dir

    out = tmp_path / "run"
    out.mkdir()
    (out / "log.csv").write_text("my own log\n")  # not in any manifest
    with pytest.raises(UserError, match=r"--force would overwrite log\.csv, which sadp-mf did not write"):
        _prepare_dir(out, True, False, smoke_cfg)
    assert (out / "log.csv").read_text() == "my own log\n"


def test_force_refuses_when_the_input_config_is_the_run_directorys_own(tmp_path, smoke_cfg):
    from sadp_mf.run import _prepare_dir

    out = tmp_path / "run"
    _fake_run_dir(out, smoke_cfg)
    with pytest.raises(UserError, match="is the run directory's own config.yaml"):
        _prepare_dir(out, True, False, smoke_cfg, config_path=out / "config.yaml")
    assert (out / "config.yaml").is_file()


def test_resume_with_nothing_yet_starts_from_scratch_and_says_so(tmp_path, smoke_cfg):
    from sadp_mf.run import _prepare_dir
    from sadp_mf.sadp.checkpoint import CHECKPOINT

    notes = []
    assert _prepare_dir(tmp_path / "new", False, True, smoke_cfg, notify=notes.append) is False
    assert "nothing to resume yet" in notes[-1] and "starting from scratch" in notes[-1]
    out = tmp_path / "run"
    _fake_run_dir(out, smoke_cfg)  # killed before its first checkpoint: was "no checkpoint to resume from"
    assert _prepare_dir(out, False, True, smoke_cfg, notify=notes.append) is False
    assert "no checkpoint yet" in notes[-1]
    (out / CHECKPOINT).write_bytes(b"")
    assert _prepare_dir(out, False, True, smoke_cfg, notify=notes.append) is True and len(notes) == 2


def test_a_malformed_config_yaml_on_resume_is_one_line(tmp_path, smoke_cfg):
    from sadp_mf.run import _prepare_dir

    out = tmp_path / "run"
    _fake_run_dir(out, smoke_cfg)
    (out / "config.yaml").write_bytes(b"problem: [\x00")
    with pytest.raises(UserError, match="config.yaml: a binary file"):
        _prepare_dir(out, False, True, smoke_cfg)
    (out / "config.yaml").write_text("problem:\n  gamma: [0.9\n")
    with pytest.raises(UserError, match=r"config.yaml: malformed YAML at line \d+"):
        _prepare_dir(out, False, True, smoke_cfg)


def test_non_finite_metrics_are_found():
    from sadp_mf.run import _non_finite

    assert _non_finite({"a": 1.0, "b": [0.0, float("nan")], "c": {"d": float("inf")}, "e": "x"}) == ["b[1]", "c.d"]
    assert _non_finite({"a": 1, "b": [0.5], "c": None}) == []


# ------------------------------------------------------------------------------------------------------------
# buffers that are not what they claim


def _tiny_buffer(path, m=20, **attrs):
    import torch
    from tensordict import TensorDict

    from sadp_mf.data.buffer import save_h5

    g = np.random.default_rng(0)
    cols = {"x": (m, 2), "u": (m, 1), "w": (m, 1), "U": (m,), "x_next": (m, 2), "h_next": (m,)}
    data = TensorDict({k: torch.from_numpy(g.uniform(-0.3, 0.3, s)) for k, s in cols.items()}, batch_size=[m])
    return save_h5(path, data, attrs=attrs)


def test_buffer_files_are_checked_before_h5py_reads_them(tmp_path):
    import h5py

    from sadp_mf.data.buffer import load_h5

    junk = tmp_path / "junk.h5"
    junk.write_bytes(b"PK\x03\x04 not hdf5 at all" * 10)
    with pytest.raises(UserError, match="not an HDF5 file"):
        load_h5(junk)
    with pytest.raises(UserError, match="is a directory"):
        load_h5(tmp_path)
    path = _tiny_buffer(tmp_path / "d.h5")
    with h5py.File(path, "r+") as f:
        f["x"][3, 1] = 3e7  # finite but absurd: was reported as a divergence after training on it
    with pytest.raises(UserError, match=r"dataset 'x' row 3 holds \[.*\]; values of a D_M are at most 1e\+06"):
        load_h5(path)


def test_a_buffer_without_its_digest_must_name_this_plant(tmp_path, smoke_cfg):
    import json

    from sadp_mf.config import config_to_dict
    from sadp_mf.run import _check_buffer_plant

    other = config_to_dict(smoke_cfg)
    other["plant"]["overrides"]["damping_scale"] = 0.7
    with pytest.raises(UserError, match="names another plant"):
        _check_buffer_plant("b.h5", {"config": json.dumps(other)}, smoke_cfg)
    with pytest.raises(UserError, match="cannot tell which plant"):
        _check_buffer_plant("b.h5", {}, smoke_cfg)
    _check_buffer_plant("b.h5", {"config": json.dumps(config_to_dict(smoke_cfg))}, smoke_cfg)


# ------------------------------------------------------------------------------------------------------------
# the deployed policy's callable


@pytest.fixture
def policy():
    from sadp_mf.policy import DeployedPolicy

    g = np.random.default_rng(1)
    layers = [(g.normal(size=(16, 2)), g.normal(size=16)), (g.normal(size=(1, 16)), g.normal(size=1))]
    return DeployedPolicy(layers, "relu", np.array([0.35, 0.35]), np.array([0.79]))


@pytest.mark.parametrize(
    "x, what",
    [
        (None, "x is NoneType"),
        ("0.1, 0.2", "x is str"),
        (3.0, r"shape \(\)"),
        ([[1.0, 2.0], [3.0]], "not an array of numbers"),
        (np.zeros((2, 3, 2)), r"shape \(2, 3, 2\)"),  # was accepted
        (np.zeros(3), r"shape \(3,\)"),
        (np.zeros((4, 3)), r"shape \(4, 3\)"),
        (np.array([0.1 + 1j, 0.0]), "dtype complex128"),  # was accepted, the imaginary part dropped
        (np.array([True, False]), "dtype bool"),
        (np.array([np.nan, 0.0]), r"row 0 is \[nan, 0.0\]"),  # was a NaN action
        (np.array([[0.0, 0.0], [0.0, np.inf]]), r"row 1 is \[0.0, inf\]"),
    ],
)
def test_the_policy_refuses_what_is_not_a_finite_state(policy, x, what):
    with pytest.raises(ValueError, match="policy: x") as e:
        policy(x)
    assert re.search(what, str(e.value)) and "\n" not in str(e.value)


def test_the_policy_still_takes_every_real_state(policy):
    x = np.array([[0.1, -0.2], [0.3, 0.0]])
    batch = policy(x)
    assert batch.shape == (2, 1) and np.isfinite(batch).all()
    for one in (x[0], x[:1], x[0].tolist(), x[:1].astype(np.float32), np.array([1, 0])):
        u = policy(one)
        assert u.shape == (1, 1)
    assert np.allclose(policy(x[0]), batch[:1], rtol=1e-12, atol=1e-15)
    assert policy(np.zeros((0, 2))).shape == (0, 1)


# ------------------------------------------------------------------------------------------------------------
# faults: a full disk, a checkpoint that does not fit, SIGTERM and Ctrl-C

TINY = [
    "training.pi_iterations=2",
    "data.transitions=300",
    "dynamics.steps=30",
    "training.initial_fit_steps=30",
    "training.constraint_pool=256",
    "eval_steps=20",
]


def test_a_full_disk_keeps_the_last_good_checkpoint_and_a_foreign_one_is_refused(tmp_path, monkeypatch):
    import errno

    import torch

    from sadp_mf.run import run_experiment
    from sadp_mf.sadp import checkpoint as ckpt

    cfg = load_config(SMOKE, TINY)
    out = tmp_path / "run"
    real_write, calls = ckpt._write_all, []

    def write(path, data):  # the first checkpoint (iteration 0) is written, the next finds the disk full
        calls.append(path)
        if len(calls) > 1:
            with open(path, "wb") as fh:
                fh.write(bytes(data[:100]))
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_write(path, data)

    monkeypatch.setattr(ckpt, "_write_all", write)
    with pytest.raises(
        UserError, match=r"checkpoint\.pt: could not be written after PI iteration 1 \(No space left"
    ) as e:
        run_experiment(cfg, out)
    assert "the last good checkpoint is kept; resume with --resume" in str(e.value)
    state = ckpt.load_checkpoint(out)
    assert state["iteration"] == 0 and not list(out.glob(".*.tmp"))  # the good one, no temporary file
    monkeypatch.setattr(ckpt, "_write_all", real_write)
    state["nets"]["actor"] = {k: torch.zeros(3, 3) for k in state["nets"]["actor"]}  # wrong tensor shapes
    ckpt.save_checkpoint(out, {k: v for k, v in state.items() if k != "format"})
    with pytest.raises(UserError, match=r"checkpoint\.pt: does not fit this run's config"):
        run_experiment(cfg, out, resume=True)  # was a size-mismatch RuntimeError


@pytest.mark.parametrize("sig, code, name", [("SIGTERM", 143, "terminated (SIGTERM)"), ("SIGINT", 130, "interrupted")])
def test_sigterm_and_ctrl_c_say_where_the_run_can_be_resumed(capsys, monkeypatch, tmp_path, sig, code, name):
    import os
    import signal

    import sadp_mf.run

    def run_experiment(*a, **kw):  # the signal arrives in the middle of the run
        os.kill(os.getpid(), getattr(signal, sig))
        raise AssertionError("the signal did not interrupt")

    monkeypatch.setattr(sadp_mf.run, "run_experiment", run_experiment)
    # the handlers as an interactive shell leaves them: a background job's parent ignores SIGINT, and the CLI
    # keeps an ignored signal ignored (put back after the test)
    inherited = {
        s: signal.signal(s, d)
        for s, d in ((signal.SIGTERM, signal.SIG_DFL), (signal.SIGINT, signal.default_int_handler))
    }
    try:
        before = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)
        got, _, err = _main(capsys, "run", SMOKE, "--out", tmp_path / "run", "--set", "seed=3")
        after = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)
    finally:
        for signum, handler in inherited.items():
            signal.signal(signum, handler)
    assert got == code  # Ctrl-C was a silent exit 130 (typer turns the KeyboardInterrupt into Exit(130))
    assert err.strip().splitlines() == [
        f"sadp-mf: {name}; the run can be resumed with: sadp-mf run {SMOKE} --out {tmp_path / 'run'} "
        "--set seed=3 --resume"
    ]
    assert after == before  # handlers restored


@pytest.mark.slow  # a real training run in a subprocess
def test_sigterm_in_a_real_run_leaves_no_temporary_file(tmp_path):
    # the kill lands while iteration 0's checkpoint or iterate is written or during the first PI iteration: it
    # left a .checkpoint.pt.*.tmp (the default SIGTERM action runs no cleanup)
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "run"
    sets = [a for s in ["training.pi_iterations=40", *TINY[1:]] for a in ("--set", s)]
    proc = subprocess.Popen(
        [sys.executable, "-m", "sadp_mf.cli", "run", str(SMOKE), "--out", str(out), *sets],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.time() + 120
    while not (out / "checkpoint.pt").exists() and time.time() < deadline:  # iteration 0's, or while writing it
        time.sleep(0.02)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("sadp-mf: terminated (SIGTERM); the run can be resumed with: ")
    assert lines[0].endswith("--resume") and f"--out {out}" in lines[0]
    assert not list(out.rglob(".*.tmp"))


def test_an_interrupt_just_after_the_temporary_file_is_created_removes_it(tmp_path, monkeypatch):
    # the CLI turns SIGTERM and Ctrl-C into exceptions at any bytecode: one landing right after the temporary
    # file exists (before its name was bound, with tempfile.mkstemp) left it behind
    import os

    import sadp_mf.atomic as atomic

    real_open = os.open

    def open_then_interrupt(*args, **kwargs):
        os.close(real_open(*args, **kwargs))
        raise KeyboardInterrupt

    monkeypatch.setattr(atomic.os, "open", open_then_interrupt)
    with pytest.raises(KeyboardInterrupt):
        atomic.atomic_write(tmp_path / "policy.safetensors", lambda tmp: None)
    assert list(tmp_path.iterdir()) == []
