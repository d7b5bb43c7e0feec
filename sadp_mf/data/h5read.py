"""Reading a D_M file's datasets and attributes with h5py (no torch), in this process or, for a file without
metadata checksums, in a child process with a timeout.

HDF5's file format from v110 on checksums its metadata; ``save_h5`` writes it so and keeps text attributes in
the checksummed object header, and a corrupted byte is then a clean read error. The older format (superblock
version 0 or 1: buffers written before, or by other tools) has no checksums, and a corrupted attribute made HDF5
read for minutes (found by tests/test_fuzz.py); h5py can also crash the process on such files. Those are read
in a child process, which is killed after ``TIMEOUT`` seconds; either way the failure is one UserError line.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import h5py
import numpy as np

from sadp_mf.errors import UserError

HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"
TIMEOUT = 30.0  # seconds for the child to read an old-format file (a real buffer takes well under one)


def _attr(value):
    """An attribute as a plain Python value (text as str, whether stored fixed-length or variable-length)."""
    if isinstance(value, np.generic):
        value = value.item()
    return value.decode("utf-8", errors="replace") if isinstance(value, bytes) else value


def superblock_version(path: Path) -> int:
    """The HDF5 superblock version (0-3), after checking the signature (at 0, or 512, 1024, ... after a user
    block); anything else is refused before h5py opens it."""
    try:
        size = path.stat().st_size
        with open(path, "rb") as fh:
            offset = 0
            while offset + len(HDF5_SIGNATURE) < size:
                fh.seek(offset)
                if fh.read(len(HDF5_SIGNATURE)) == HDF5_SIGNATURE:
                    version = fh.read(1)
                    return version[0] if version else -1
                offset = 512 if offset == 0 else 2 * offset
    except OSError as e:
        raise UserError(f"{path}: cannot be read ({e.strerror or e})") from None
    raise UserError(f"{path}: not an HDF5 file (no HDF5 signature); a buffer is written by `sadp-mf collect`")


def read_h5(path: Path, ndim: dict[str, int], schema_version: int) -> tuple[dict[str, np.ndarray], dict]:
    """The datasets ``ndim`` names (with their dimensions checked) and the attributes of an HDF5 file."""
    path = Path(path)
    version = superblock_version(path)
    if version < 2:
        return _read_in_child(path, ndim, schema_version)
    return _read(path, ndim, schema_version)


def _read(path: Path, ndim: dict[str, int], schema_version: int) -> tuple[dict[str, np.ndarray], dict]:
    size = path.stat().st_size
    try:
        with h5py.File(path, "r") as f:
            attrs = {k: _attr(v) for k, v in f.attrs.items()}
            version = attrs.get("schema_version")
            if version != schema_version:
                raise UserError(f"{path}: schema_version {version!r} is not supported (expected {schema_version})")
            missing = [k for k in ndim if k not in f]
            if missing:
                raise UserError(f"{path}: missing dataset(s) {', '.join(missing)}")
            arrays = {}
            for key, nd in ndim.items():
                ds = f[key]
                if not isinstance(ds, h5py.Dataset) or ds.ndim != nd or ds.dtype.kind != "f":
                    shape, dtype = getattr(ds, "shape", None), getattr(ds, "dtype", None)
                    raise UserError(f"{path}: dataset {key!r} has shape {shape} dtype {dtype}, expected {nd}-d floats")
                logical = ds.size * ds.dtype.itemsize
                if logical > 100 * size + 2**20:  # a corrupt header claiming more than the file can hold
                    raise UserError(
                        f"{path}: dataset {key!r} claims shape {ds.shape} ({logical} bytes) in a file of {size} bytes"
                    )
                arrays[key] = ds[...]
    except UserError:
        raise
    except Exception as e:  # h5py raises OSError, KeyError, ValueError, RuntimeError, ... on a corrupt file
        msg = str(e).splitlines()[0][:200] if str(e) else type(e).__name__
        raise UserError(f"{path}: not a readable HDF5 buffer ({msg})") from None
    return arrays, attrs


def _read_in_child(path: Path, ndim: dict[str, int], schema_version: int) -> tuple[dict[str, np.ndarray], dict]:
    root = str(Path(__file__).resolve().parents[2])  # this very package, not another install
    env = {**os.environ, "PYTHONPATH": root + os.pathsep + os.environ.get("PYTHONPATH", "")}
    with tempfile.TemporaryDirectory(prefix="sadp-mf-h5-") as tmp:
        cmd = [sys.executable, "-c", "from sadp_mf.data.h5read import _child; _child()", str(path)]
        cmd += [json.dumps(ndim), str(schema_version), tmp]
        try:
            res = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=TIMEOUT)
        except subprocess.TimeoutExpired:
            raise UserError(
                f"{path}: HDF5 was still reading it after {TIMEOUT:g} s (an old-format file without checksums: "
                "corrupt?); collect it again"
            ) from None
        if res.returncode == 2:
            raise UserError(res.stderr.strip().splitlines()[-1] if res.stderr.strip() else f"{path}: unreadable")
        if res.returncode != 0:
            raise UserError(
                f"{path}: HDF5 failed reading it (exit {res.returncode}; an old-format file without checksums: "
                "corrupt?); collect it again"
            )
        with np.load(Path(tmp) / "arrays.npz", allow_pickle=False) as z:
            arrays = {k: z[k] for k in ndim}
        attrs = json.loads((Path(tmp) / "attrs.json").read_text(encoding="utf-8"))
    return arrays, attrs


def _child() -> None:
    path, ndim, version, out = sys.argv[1], json.loads(sys.argv[2]), int(sys.argv[3]), Path(sys.argv[4])
    try:
        arrays, attrs = _read(Path(path), ndim, version)
    except UserError as e:
        print(str(e), file=sys.stderr)
        sys.exit(2)
    np.savez(out / "arrays.npz", **arrays)
    plain = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in attrs.items()}
    (out / "attrs.json").write_text(json.dumps(plain, default=str), encoding="utf-8")
