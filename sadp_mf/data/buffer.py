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
from sadp_mf.errors import UserError

logging.getLogger("torchrl").setLevel(logging.WARNING)  # silence its per-buffer INFO line

SCHEMA_VERSION = 1
HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"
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
    from sadp_mf.outputs import check_free_space, check_writable_dir

    path = Path(path)
    if path.exists() and not force:
        raise UserError(f"{path}: file exists; pass --force to overwrite it")
    check_writable_dir(path.parent, str(path))
    # h5py crashes the process (SIGSEGV) on a full disk rather than raising: refuse before writing
    check_free_space(path.parent, sum(data[k].numel() * 8 for k in KEYS.all()) + 2**20, str(path))

    def write(tmp: str) -> None:
        with h5py.File(tmp, "w") as f:
            for key in KEYS.all():
                f.create_dataset(key, data=data[key].numpy().astype(np.float64))
            f.attrs["schema_version"] = SCHEMA_VERSION
            f.attrs["created"] = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
            for k, v in attrs.items():
                f.attrs[k] = v

    try:
        return atomic_write(path, write)  # on failure the temporary file is removed, an older file kept
    except OSError as e:
        raise UserError(f"{path}: could not be written ({e.strerror or e}); nothing was written") from None


def _check_signature(path: Path) -> None:
    """An HDF5 file starts with its 8-byte signature at offset 0, or at 512, 1024, 2048, ... after a user block:
    anything else is refused before h5py opens it (h5py's own errors on arbitrary bytes are not all clean)."""
    try:
        size = path.stat().st_size
        with open(path, "rb") as fh:
            offset = 0
            while offset + len(HDF5_SIGNATURE) <= size:
                fh.seek(offset)
                if fh.read(len(HDF5_SIGNATURE)) == HDF5_SIGNATURE:
                    return
                offset = 512 if offset == 0 else 2 * offset
    except OSError as e:
        raise UserError(f"{path}: cannot be read ({e.strerror or e})") from None
    raise UserError(f"{path}: not an HDF5 file (no HDF5 signature); a buffer is written by `sadp-mf collect`")


def load_h5(path: str | Path) -> tuple[TensorDict, dict]:
    """Read and check a D_M file. Returns (TensorDict of batch size (M,), attributes)."""
    path = Path(path)
    if path.is_dir():
        raise UserError(f"{path}: is a directory, not an HDF5 buffer file")
    if not path.is_file():
        raise UserError(f"{path}: buffer file not found")
    _check_signature(path)
    try:
        with h5py.File(path, "r") as f:
            attrs = {k: (v.item() if isinstance(v, np.generic) else v) for k, v in f.attrs.items()}
            version = attrs.get("schema_version")
            if version != SCHEMA_VERSION:
                raise UserError(f"{path}: schema_version {version!r} is not supported (expected {SCHEMA_VERSION})")
            missing = [k for k in KEYS.all() if k not in f]
            if missing:
                raise UserError(f"{path}: missing dataset(s) {', '.join(missing)}")
            arrays = {}
            for key in KEYS.all():
                ds = f[key]
                if ds.ndim != _NDIM[key] or ds.dtype.kind != "f":
                    raise UserError(
                        f"{path}: dataset {key!r} has shape {ds.shape} dtype {ds.dtype}, expected {_NDIM[key]}-d floats"
                    )
                arrays[key] = ds[...]
    except UserError:
        raise
    except (OSError, KeyError, ValueError) as e:
        raise UserError(f"{path}: not a readable HDF5 buffer ({str(e).splitlines()[0]})") from None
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
