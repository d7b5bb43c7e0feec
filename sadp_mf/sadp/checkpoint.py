"""Checkpoints of a SADP run, written after every PI iteration, atomically (temporary file, then rename).

Contents: the four networks, their optimisers, the learned dynamics model (model-free), the random generator's
state, the iteration counter, the log, the constraint and monitor states. Loaded with
``torch.load(weights_only=True)``: tensors and plain containers only, no arbitrary unpickling; a tampered or
truncated file is refused with a clear error.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import torch

from sadp_mf.errors import UserError

CHECKPOINT = "checkpoint.pt"
FORMAT = "sadp-mf-checkpoint-1"


def save_checkpoint(directory: Path, state: dict) -> Path:
    """Write ``state`` to DIR/checkpoint.pt atomically."""
    path = Path(directory) / CHECKPOINT
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        torch.save({"format": FORMAT, **state}, tmp)
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def load_checkpoint(directory: Path) -> dict:
    """Read DIR/checkpoint.pt; refuses anything that is not a sadp-mf checkpoint."""
    path = Path(directory) / CHECKPOINT
    if not path.is_file():
        raise UserError(f"{path}: no checkpoint to resume from")
    try:
        state = torch.load(path, weights_only=True, map_location="cpu")
    except Exception as e:  # unpickling errors, truncation, foreign objects
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise UserError(f"{path}: unreadable or unsafe checkpoint ({msg[:200]})") from None
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise UserError(f"{path}: not a sadp-mf checkpoint")
    return state
