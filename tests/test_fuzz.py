"""Property-based fuzzing (hypothesis) of the user-facing boundary (issue 24): mutated experiment files, mutated
CLI arguments and mutated buffer bytes each end in exit 0 or one line ``sadp-mf: error: ...`` with exit 2 (or
a UserError from the buffer loader), never a traceback, and an accepted config holds no non-finite number.

Nothing here trains: configs go through ``sadp-mf check`` (the run's own validation, without running) and every
generated ``run`` / ``collect`` is aimed at an output that makes it stop before any work. The examples are
derandomized (the same ones every time, no example database) and few: the whole file takes a few seconds.
"""

from __future__ import annotations

import copy
import math
import os
from functools import cache
from pathlib import Path

import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sadp_mf.config import config_to_dict, load_config
from sadp_mf.data.buffer import MAX_ABS_VALUE, load_h5
from sadp_mf.errors import UserError

from .conftest import SMOKE
from .test_hostile import _main, _tiny_buffer

# SADP_MF_FUZZ_EXAMPLES=2000 hunts longer, with fresh random examples (the suite's 40 are the same every time)
_HUNT = int(os.environ.get("SADP_MF_FUZZ_EXAMPLES", "0"))
FUZZ = settings(
    max_examples=_HUNT or 40,
    deadline=None,
    derandomize=not _HUNT,
    database=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)

SMOKE_RAW = yaml.safe_load(SMOKE.read_text())


def _leaves(node, path=()):
    """Every key path of the resolved smoke config (sections, values, list items): what a mutation replaces."""
    out = [path] if path else []
    if isinstance(node, dict):
        for k, v in node.items():
            out += _leaves(v, (*path, k))
    elif isinstance(node, list):
        for i, v in enumerate(node[:2]):
            out += _leaves(v, (*path, i))
    return out


PATHS = _leaves(config_to_dict(load_config(SMOKE))) + [("problem", "gama"), ("nope",), ("data", "buffer")]
TEXT = st.text(st.characters(exclude_categories=("Cs",)), max_size=12)  # no lone surrogates (not UTF-8)
HOSTILE = st.one_of(
    st.sampled_from(
        [math.inf, -math.inf, math.nan, True, False, 0, -1, -0.0, 1e-300, 10**30, 2**63, 1e308, -1e308]
        + ["", "text", "1e3", ".inf", "~", [], [1, 2, 3], [math.inf, 0.0], [True], {}, {"a": 1}, None]
    ),
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(-(10**20), 10**20),
    TEXT,
    st.lists(st.one_of(st.floats(), st.booleans(), st.integers()), max_size=4),
)


def _set(raw, path, value) -> None:
    node = raw
    for i, key in enumerate(path[:-1]):
        nxt = path[i + 1]
        if isinstance(node, dict):
            if not isinstance(node.get(key), dict | list):
                node[key] = [] if isinstance(nxt, int) else {}
            node = node[key]
        elif isinstance(node, list) and isinstance(key, int):
            while len(node) <= key:
                node.append({} if isinstance(nxt, str) else [])
            node = node[key]
        else:
            return  # the path no longer fits the mutated file: leave it
    last = path[-1]
    if isinstance(node, dict):
        node[last] = value
    elif isinstance(node, list) and isinstance(last, int):
        while len(node) <= last:
            node.append(0.5)
        node[last] = value


def _all_finite(node) -> bool:
    if isinstance(node, float):
        return math.isfinite(node)
    if isinstance(node, dict):
        return all(_all_finite(v) for v in node.values())
    if isinstance(node, list):
        return all(_all_finite(v) for v in node)
    return True


def _exit_0_or_one_error_line(code: int, err: str, out: str = "") -> None:
    assert code in (0, 2), (code, err)
    assert "Traceback" not in err
    if code == 2 and not err.strip() and "Usage:" in out:  # a bare `sadp-mf`: the help text, exit 2
        return
    if code == 2:
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("sadp-mf: error: "), err


@FUZZ
@given(mutations=st.lists(st.tuples(st.sampled_from(PATHS), HOSTILE), min_size=1, max_size=3))
def test_mutated_experiment_files(tmp_path, capsys, mutations):
    raw = copy.deepcopy(SMOKE_RAW)
    for path, value in mutations:
        _set(raw, path, value)
    p = tmp_path / "mutated.yaml"
    p.write_text(yaml.safe_dump(raw, allow_unicode=True), encoding="utf-8")
    code, _, err = _main(capsys, "check", p)
    _exit_0_or_one_error_line(code, err)
    if code == 0:  # accepted: nothing non-finite, and a run would get past its checks too
        assert _all_finite(config_to_dict(load_config(p)))


SET_KEYS = st.one_of(st.sampled_from([".".join(map(str, p)) for p in PATHS]), TEXT)
SET_VALUES = st.one_of(
    st.sampled_from(
        [".inf", "-.inf", ".nan", "true", "no", "[1, 2", "{a: 1}", "!!python/name:os.system", "1e999", "-1", "0"]
        + ["99999999999999999999", "null", "~", "'", '"', "[[[[]]]]", "&a [*a]", "*x", "[.nan, 0]", "0x10"]
    ),
    TEXT,
)
NUMBERS = st.one_of(st.sampled_from(["-1", "0", "1", "1e3", "true", "", "9" * 30, "nan", "2.5"]), TEXT)


@cache
def _fixtures() -> dict[str, Path]:
    """Odd files to point arguments at (made once; the examples only read them)."""
    import tempfile

    d = Path(tempfile.mkdtemp(prefix="sadp-mf-fuzz-"))
    (d / "file").write_text("a user's file\n")
    (d / "junk.h5").write_bytes(b"\x00\xff" * 64)
    (d / "empty").write_bytes(b"")
    (d / "dir").mkdir()
    (d / "latin1.yaml").write_bytes("name: caf\xe9\n".encode("latin-1"))
    return {
        "file": d / "file",
        "junk": d / "junk.h5",
        "empty": d / "empty",
        "dir": d / "dir",
        "latin1": d / "latin1.yaml",
        "missing": d / "missing",
        "smoke": SMOKE,
    }


FILES = st.sampled_from(["file", "junk", "empty", "dir", "latin1", "missing", "smoke"])


@st.composite
def _argv(draw) -> list[str]:
    f = _fixtures()
    name = lambda: str(f[draw(FILES)])  # noqa: E731
    sets = [a for _ in range(draw(st.integers(0, 2))) for a in ("--set", f"{draw(SET_KEYS)}={draw(SET_VALUES)}")]
    kind = draw(st.sampled_from(["check", "run", "collect", "info", "verify", "junk"]))
    if kind == "check":
        return ["check", name(), *sets, *(["--seed", draw(NUMBERS)] if draw(st.booleans()) else [])]
    if kind == "run":  # --out an existing file: refused before any work, whatever else is right
        flags = draw(st.lists(st.sampled_from(["--force", "--resume", "--seed=-1", "--seed=3"]), max_size=2))
        return ["run", name(), "--out", str(f["file"]), *flags, *sets]
    if kind == "collect":  # --out an existing file without --force: refused before collecting
        return ["collect", name(), "--out", str(f["file"]), "--transitions", draw(NUMBERS), "--seed", draw(NUMBERS)]
    if kind == "info":
        return ["info", name(), *(["--json"] if draw(st.booleans()) else [])]
    if kind == "verify":  # never a run directory: stops at its checks
        opts = ["--states", draw(NUMBERS), "--steps", draw(NUMBERS), "--disturbance", draw(TEXT)]
        return ["verify", name(), *opts, "--kernel", draw(st.sampled_from(["plant", "model", "x"]))]
    return draw(st.lists(st.one_of(TEXT, st.sampled_from(["--set", "--out", "--force", "-h"])), max_size=4))


@FUZZ
@given(argv=_argv())
def test_mutated_cli_arguments(capsys, argv):
    if argv and argv[0] in ("bench", "compare"):  # could start real work: not fuzzed here
        return
    code, out, err = _main(capsys, *argv)
    _exit_0_or_one_error_line(code, err, out)


@cache
def _buffer_bytes() -> bytes:
    import tempfile

    return _tiny_buffer(Path(tempfile.mkdtemp(prefix="sadp-mf-fuzz-")) / "d.h5").read_bytes()


@FUZZ
@given(data=st.data())
def test_mutated_buffer_bytes(tmp_path, data):
    raw = bytearray(_buffer_bytes())
    kind = data.draw(st.sampled_from(["flip", "truncate", "zero", "splice"]))
    if kind == "flip":
        for offset, byte in data.draw(
            st.lists(st.tuples(st.integers(0, len(raw) - 1), st.integers(0, 255)), min_size=1, max_size=8)
        ):
            raw[offset] = byte
    elif kind == "truncate":
        raw = raw[: data.draw(st.integers(0, len(raw) - 1))]
    elif kind == "zero":
        start = data.draw(st.integers(0, len(raw) - 1))
        raw[start : start + data.draw(st.integers(1, 512))] = bytes(min(512, len(raw) - start))
    else:
        start = data.draw(st.integers(0, len(raw)))
        raw[start:start] = data.draw(st.binary(min_size=1, max_size=64))
    p = tmp_path / "mutated.h5"
    p.write_bytes(bytes(raw))
    try:
        td, _ = load_h5(p)
    except UserError as e:
        assert "\n" not in str(e) and str(p) in str(e)
        return
    for key in td.keys():  # accepted: every value finite and sane
        a = td[key].numpy()
        assert (abs(a) <= MAX_ABS_VALUE).all()
