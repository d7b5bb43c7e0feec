"""D_M in memory (a TorchRL replay buffer over TensorDict storage) and on disk (HDF5, read by other tools).

File layout (schema version 1):
    datasets  x (M, 2), u (M, 1), w (M, 1), U (M,), x_next (M, 2), h_next (M,)   float64
    attributes  schema_version, config_digest, plant_xml_digest, seed, created (ISO 8601 UTC), config (JSON)

Files are written to a temporary file in the target directory and renamed into place, so a crash never leaves
a half-written buffer under the final name. Loading checks the schema version, the datasets, their shapes and
dtypes, and refuses a truncated or corrupt file with a :class:`~sadp_mf.errors.UserError`.
"""

from __future__ import annotations

import datetime as _dt
import logging
from dataclasses import dataclass, fields
from pathlib import Path

import h5py
import numpy as np
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers import RandomSampler

from sadp_mf.atomic import atomic_write
from sadp_mf.data.h5read import read_h5
from sadp_mf.errors import UserError
from sadp_mf.outputs import check_free_space, check_writable_dir

logging.getLogger("torchrl").setLevel(logging.WARNING)  # silence its per-buffer INFO line

SCHEMA_VERSION = 1
MAX_ABS_VALUE = 1e6  # far above any column of a D_M of this plant (states in rad and rad/s, inputs in rad)


@dataclass(frozen=True)
class BufferKeys:
    """The keys of a transition, declared once: the same names in the TensorDict and in the HDF5 file."""

    x: str = "x"
    u: str = "u"
    w: str = "w"
    U: str = "U"
    x_next: str = "x_next"
    h_next: str = "h_next"

    def all(self) -> tuple[str, ...]:
        return tuple(getattr(self, f.name) for f in fields(self))


KEYS = BufferKeys()
_NDIM = {KEYS.x: 2, KEYS.u: 2, KEYS.w: 2, KEYS.U: 1, KEYS.x_next: 2, KEYS.h_next: 1}


def make_replay_buffer(
    data: TensorDict, *, batch_size: int, generator: torch.Generator | None = None
) -> TensorDictReplayBuffer:
    """A replay buffer holding D_M, sampling uniformly with replacement.

    Examples:
        >>> td = TensorDict({"x": torch.zeros(10, 2)}, batch_size=[10])
        >>> rb = make_replay_buffer(td, batch_size=4, generator=torch.Generator().manual_seed(0))
        >>> rb.sample()["x"].shape
        torch.Size([4, 2])
    """
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(data.shape[0]),
        sampler=RandomSampler(),
        batch_size=batch_size,
        generator=generator,
    )
    rb.extend(data)
    return rb


def save_h5(path: str | Path, data: TensorDict, *, attrs: dict, force: bool = False) -> Path:
    """Write D_M atomically (temporary file, then rename). Refuses to overwrite without force."""
    path = Path(path)
    if path.exists() and not force:
        raise UserError(f"{path}: file exists; pass --force to overwrite it")
    check_writable_dir(path.parent, str(path))
    # h5py on a full disk crashed the process (rc 139, in the issue) or raised from its temporary file: refuse first
    check_free_space(path.parent, sum(data[k].numel() * 8 for k in KEYS.all()) * 11 // 10 + 2**16, str(path))

    def write(tmp: str) -> None:
        # the v110 file format checksums its metadata (superblock, object headers, attributes) and fletcher32 each
        # dataset's chunks: a corrupted byte is then a clean read error, where the old format let HDF5 read a
        # corrupted attribute for minutes (found by tests/test_fuzz.py)
        with h5py.File(tmp, "w", libver=("v110", "latest")) as f:
            for key in KEYS.all():
                f.create_dataset(key, data=data[key].numpy().astype(np.float64), fletcher32=True)
            f.attrs["schema_version"] = SCHEMA_VERSION
            created = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
            for k, v in {"created": created, **attrs}.items():
                # text as fixed-length UTF-8 bytes: kept in the (checksummed) object header, where h5py's default
                # variable-length strings live in the global heap, which has no checksum
                f.attrs[k] = np.bytes_(v.encode("utf-8")) if isinstance(v, str) else v

    try:
        return atomic_write(path, write)  # on failure the temporary file is removed, an older file kept
    except OSError as e:
        raise UserError(f"{path}: could not be written ({e.strerror or e}); nothing was written") from None


def load_h5(path: str | Path) -> tuple[TensorDict, dict]:
    """Read and check a D_M file. Returns (TensorDict of batch size (M,), attributes)."""
    path = Path(path)
    if path.is_dir():
        raise UserError(f"{path}: is a directory, not an HDF5 buffer file")
    if not path.is_file():
        raise UserError(f"{path}: buffer file not found")
    arrays, attrs = read_h5(path, _NDIM, SCHEMA_VERSION)  # signature, format, schema, shapes (h5read.py)
    M = arrays[KEYS.x].shape[0]
    if M == 0 or any(a.shape[0] != M for a in arrays.values()):
        raise UserError(
            f"{path}: datasets have inconsistent or zero lengths { {k: a.shape[0] for k, a in arrays.items()} }"
        )
    n, m = arrays[KEYS.x].shape[1], arrays[KEYS.u].shape[1]
    if arrays[KEYS.x_next].shape[1] != n or arrays[KEYS.w].shape[1] < 1 or m < 1:
        raise UserError(f"{path}: x_next must have the width of x ({n}); u and w at least 1 column")
    if not all(np.isfinite(a).all() for a in arrays.values()):
        raise UserError(f"{path}: buffer holds NaN or Inf values")
    for key, a in arrays.items():  # finite but absurd: refused here rather than reported as a divergence later
        big = np.abs(a) > MAX_ABS_VALUE
        if big.any():
            row = int(np.argwhere(big)[0][0])
            raise UserError(
                f"{path}: dataset {key!r} row {row} holds {a[row].tolist()}; values of a D_M are at most "
                f"{MAX_ABS_VALUE:g} in magnitude (states in rad and rad/s, inputs in rad)"
            )
    td = TensorDict(
        {k: torch.from_numpy(np.ascontiguousarray(a, dtype=np.float64)) for k, a in arrays.items()},
        batch_size=[M],
    )
    return td, attrs


def summary(data: TensorDict, attrs: dict) -> dict:
    """Count, per-column ranges and attributes of a buffer, as a JSON-ready dict."""
    out: dict = {"transitions": int(data.shape[0]), "ranges": {}}
    for key in KEYS.all():
        a = data[key].numpy()
        a2 = a.reshape(a.shape[0], -1)
        out["ranges"][key] = [[float(a2[:, j].min()), float(a2[:, j].max())] for j in range(a2.shape[1])]
    out["attributes"] = {k: v for k, v in attrs.items() if k != "config"}
    return out
