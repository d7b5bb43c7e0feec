"""Hostile-input battery of issue 24, run against a source tree: each case's exit code, stderr's shape and
whether a user file was touched. Used to fill docs/robustness.md's before/after columns:

    python benchmarks/hostile.py SRC_TREE [--only NAME ...]   # SRC_TREE: a checkout of sadp-mf (its sadp_mf/)

Every case runs ``python -m sadp_mf.cli`` in a subprocess with SRC_TREE as its working directory (so that tree's
package is imported). Some cases train the smoke experiment (a few seconds to a minute each on a loaded machine).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import h5py

SRC = Path(sys.argv[1]).resolve()
SMOKE = SRC / "experiments" / "smoke.yaml"
T = Path(tempfile.mkdtemp(prefix="sadp-mf-hostile-"))
FAST = ["--set", "training.pi_iterations=1"]


def cli(*args, timeout=300, popen=False):
    cmd = [sys.executable, "-m", "sadp_mf.cli", *map(str, args)]
    env = {**os.environ, "MUJOCO_GL": "disable"}
    if popen:
        return subprocess.Popen(cmd, cwd=SRC, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        return subprocess.run(cmd, cwd=SRC, env=env, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return None


def verdict(res, *, touched: bool = False, extra: str = "") -> dict:
    if res is None:
        return {"outcome": "timeout"}
    err = res.stderr.strip()
    if "Traceback" in err:
        kind = "traceback: " + err.splitlines()[-1][:100]
    elif res.returncode == 0:
        kind = "exit 0"
    elif res.returncode < 0:
        kind = f"killed by signal {-res.returncode}"
    else:
        lines = [ln for ln in err.splitlines() if ln.startswith("sadp-mf:")]
        kind = f"exit {res.returncode}, " + (f"one line: {lines[-1][:110]}" if lines else f"stderr {err[:80]!r}")
    return {"outcome": kind + ("; USER FILE TOUCHED" if touched else "") + extra}


def run_case(*sets, out=None):
    out = out or Path(tempfile.mkdtemp(dir=T)) / "run"
    res = cli("run", SMOKE, "--out", out, *FAST, *(a for s in sets for a in ("--set", s)))
    extra = ""
    if res is not None and res.returncode == 0:
        m = json.loads((out / "metrics.json").read_text())
        extra = f" (violations {m['violations']}, max_abs_psi {m['max_abs_psi']})"
    return verdict(res, extra=extra)


def write(path: Path, data: bytes) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)
    return path


def buffer(name: str, *sets) -> Path:
    out = T / name
    res = cli("collect", SMOKE, "--out", out, "--transitions", 500, *(a for s in sets for a in ("--set", s)))
    assert res.returncode == 0, res.stderr
    return out


def case_binary_config():
    return verdict(cli("run", write(T / "bin.yaml", b"\x89PNG\r\n\x1a\n\0\0"), "--out", T / "r-bin"))


def case_latin1_config():
    return verdict(cli("run", write(T / "l1.yaml", "name: caf\xe9\n".encode("latin-1")), "--out", T / "r-l1"))


def case_directory_config():
    return verdict(cli("run", T, "--out", T / "r-dir"))


def case_huge_config():
    big = write(T / "big.yaml", ("problem:\n  Q: [" + ", ".join(["0.5"] * 1_500_000) + "]\n").encode())
    t0 = time.perf_counter()
    res = cli("run", big, "--out", T / "r-big", timeout=120)
    return {**verdict(res), "seconds": round(time.perf_counter() - t0, 1)}


def case_malformed_config_on_resume():
    d = T / "r-malformed"
    write(d / "config.yaml", b"problem: [\0\xff")
    return verdict(cli("run", SMOKE, "--out", d, "--resume"))


def case_checkpoint_wrong_shapes():
    import torch

    d = Path(tempfile.mkdtemp(dir=T)) / "run"
    assert cli("run", SMOKE, "--out", d, *FAST).returncode == 0
    state = torch.load(d / "checkpoint.pt", weights_only=True)
    state["nets"]["actor"] = {k: torch.zeros(3, 3) for k in state["nets"]["actor"]}
    torch.save(state, d / "checkpoint.pt")
    (d / "metrics.json").unlink()
    return verdict(cli("run", SMOKE, "--out", d, *FAST, "--resume"))


def case_buffer_of_another_plant_without_digest():
    b = buffer("other.h5", "plant.overrides.damping_scale=0.7")
    with h5py.File(b, "r+") as f:
        del f.attrs["plant_xml_digest"]
    return run_case(f"data.buffer={b}")


def case_buffer_with_absurd_values():
    b = buffer("absurd.h5")
    with h5py.File(b, "r+") as f:
        f["x"][3, 1] = 3e7
    return run_case(f"data.buffer={b}")


def case_out_under_a_file_run():
    write(T / "afile", b"user data\n")
    return verdict(cli("run", SMOKE, "--out", T / "afile" / "run"))


def case_out_under_a_file_collect():
    write(T / "afile", b"user data\n")
    return verdict(cli("collect", SMOKE, "--out", T / "afile" / "x.h5", "--transitions", 200))


def case_out_cannot_be_created_run():
    return verdict(cli("run", SMOKE, "--out", "/proc/sadp-mf/run"))


def case_out_cannot_be_created_collect():
    return verdict(cli("collect", SMOKE, "--out", "/proc/sadp-mf.h5", "--transitions", 200))


def case_force_and_a_user_file_in_iterates():
    d = Path(tempfile.mkdtemp(dir=T)) / "run"
    assert cli("run", SMOKE, "--out", d, *FAST).returncode == 0
    write(d / "iterates" / "mine.txt", b"mine\n")
    res = cli("run", SMOKE, "--out", d, *FAST, "--force")
    return verdict(res, touched=not (d / "iterates" / "mine.txt").is_file())


def case_force_and_a_user_file_named_log_csv():
    d = T / "r-userlog"
    write(d / "log.csv", b"my own log\n")
    res = cli("run", SMOKE, "--out", d, *FAST, "--force")
    return verdict(res, touched=(d / "log.csv").read_bytes() != b"my own log\n")


def case_collect_sidecar_is_the_input_config():
    cfg = write(T / "side" / "x.config.yaml", SMOKE.read_bytes())
    res = cli("collect", cfg, "--out", T / "side" / "x.h5", "--transitions", 200)
    return verdict(res, touched=cfg.read_bytes() != SMOKE.read_bytes())


def _signal_case(sig):
    d = Path(tempfile.mkdtemp(dir=T)) / "run"
    proc = cli("run", SMOKE, "--out", d, "--set", "training.pi_iterations=40", popen=True)
    deadline = time.time() + 300
    while not (d / "iterates" / "policy_001.safetensors").exists() and time.time() < deadline:
        time.sleep(0.02)
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=120)
    res = subprocess.CompletedProcess(proc.args, proc.returncode, out, err)
    left = [p.name for p in d.rglob(".*.tmp")]
    return verdict(res, extra=f"; temporary files left: {left}" if left else "")


def case_sigterm_mid_run():
    return _signal_case(signal.SIGTERM)


def case_ctrl_c_mid_run():
    return _signal_case(signal.SIGINT)


def case_resume_before_the_first_checkpoint():
    d = T / "r-nockpt"
    d.mkdir(parents=True, exist_ok=True)
    sys.path.insert(0, str(SRC))
    from sadp_mf.config import load_config, write_resolved

    write_resolved(load_config(SMOKE, ["training.pi_iterations=1"]), d)
    return verdict(cli("run", SMOKE, "--out", d, *FAST, "--resume"))


def _tmpfs(size: str) -> Path | None:
    mnt = Path(tempfile.mkdtemp(dir=T))
    if subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(mnt)]).returncode != 0:
        return None
    return mnt


def _umount(mnt: Path) -> None:
    subprocess.run(["umount", str(mnt)])


def case_full_disk_collect():
    mnt = _tmpfs("1M")
    if mnt is None:
        return {"outcome": "skipped (no tmpfs)"}
    try:
        return verdict(cli("collect", SMOKE, "--out", mnt / "d.h5", "--transitions", 100_000))
    finally:
        _umount(mnt)


def case_full_disk_run():
    mnt = _tmpfs("400k")  # room for the buffer, config and one checkpoint (164 kB), not for its successor
    if mnt is None:
        return {"outcome": "skipped (no tmpfs)"}
    try:
        res = cli("run", SMOKE, "--out", mnt / "run", "--set", "training.pi_iterations=8")
        left = [p.name for p in (mnt / "run").rglob(".*.tmp")]
        return verdict(res, extra=f"; temporary files left: {left}" if left else "")
    finally:
        _umount(mnt)


def case_values_pim_delta_inf():
    return run_case("pim.delta=.inf")


def case_values_x0_inf():
    return run_case("problem.x0=[.inf,0]")


def case_values_q_inf():
    return run_case("problem.Q=[.inf,1]")


def case_values_transitions_true():
    return run_case("data.transitions=true")


def case_values_transitions_1():
    return run_case("data.transitions=1")


def case_values_transitions_2():
    return run_case("data.transitions=2")


def case_values_gamma_true_collect():
    return verdict(cli("collect", SMOKE, "--out", T / "g.h5", "--transitions", 50, "--set", "problem.gamma=true"))


def case_values_huge_seed():
    return verdict(cli("collect", SMOKE, "--out", T / "s.h5", "--transitions", 50, "--set", "seed=" + "9" * 25))


POLICY_INPUTS = {
    "None": "None",
    "str": "'0.1, 0.2'",
    "scalar": "3.0",
    "(2, 3, 2)": "np.zeros((2, 3, 2))",
    "(3,)": "np.zeros(3)",
    "(4, 3)": "np.zeros((4, 3))",
    "ragged list": "[[1.0, 2.0], [3.0]]",
    "complex": "np.array([0.1 + 1j, 0.0])",
    "bool": "np.array([True, False])",
    "NaN (2,)": "np.array([np.nan, 0.0])",
    "Inf batch": "np.array([[0.0, 0.0], [0.0, np.inf]])",
}


def case_load_policy():
    d = Path(tempfile.mkdtemp(dir=T)) / "run"
    assert cli("run", SMOKE, "--out", d, *FAST).returncode == 0
    code = (
        "import json, numpy as np\nfrom sadp_mf.policy import load_policy\n"
        f"p = load_policy({str(d)!r})\nout = {{}}\n"
        f"for name, expr in {POLICY_INPUTS!r}.items():\n"
        "    try:\n        u = p(eval(expr))\n"
        "        out[name] = 'accepted, ' + ('NaN' if np.isnan(u).any() else 'finite') + ' output'\n"
        "    except ValueError as e:\n        out[name] = 'ValueError: ' + str(e)[:70]\n"
        "    except Exception as e:\n        out[name] = type(e).__name__ + ': ' + str(e)[:50]\n"
        "print(json.dumps(out))\n"
    )
    res = subprocess.run([sys.executable, "-c", code], cwd=SRC, capture_output=True, text=True)
    return json.loads(res.stdout) if res.returncode == 0 else {"outcome": res.stderr[-200:]}


CASES = {k[5:]: v for k, v in dict(globals()).items() if k.startswith("case_")}

if __name__ == "__main__":
    only = sys.argv[sys.argv.index("--only") + 1 :] if "--only" in sys.argv else list(CASES)
    results = {}
    for name in only:
        t0 = time.perf_counter()
        try:
            results[name] = CASES[name]()
        except Exception as e:  # the battery's own setup failed: say so, go on
            results[name] = {"outcome": f"setup failed: {type(e).__name__}: {e}"}
        print(f"{name}: {results[name]} ({time.perf_counter() - t0:.1f} s)", flush=True)
    print(json.dumps(results, indent=1))
    shutil.rmtree(T, ignore_errors=True)
