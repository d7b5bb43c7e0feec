"""Checkpoints of a SADP run, written after every PI iteration, atomically (temporary file, then rename).

Contents: the four networks, their optimisers, the learned dynamics model (model-free), the random generator's
state, the iteration counter, the log, the constraint and monitor states, the selected iterate. Loaded with
``torch.load(weights_only=True)``: tensors and plain containers only, no arbitrary unpickling; a tampered or
truncated file is refused with a clear error.
"""

from __future__ import annotations

import io
from pathlib import Path

import torch

from sadp_mf.atomic import atomic_write
from sadp_mf.errors import UserError

CHECKPOINT = "checkpoint.pt"
FORMAT = "sadp-mf-checkpoint-3"  # 2: the selected iterate and the initial J_c; 3: all candidates, the screen


def save_checkpoint(directory: Path, state: dict) -> Path:
    """Write ``state`` to DIR/checkpoint.pt atomically. It is serialised in memory first, so that a full disk or
    an I/O error is a plain OSError of the write (torch.save into a file raised a RuntimeError from its C++
    writer) and never touches the last good checkpoint."""
    buf = io.BytesIO()
    torch.save({"format": FORMAT, **state}, buf)
    data = buf.getbuffer()
    return atomic_write(Path(directory) / CHECKPOINT, lambda tmp: _write_all(tmp, data))


def _write_all(path: str, data) -> None:
    with open(path, "wb") as fh:
        fh.write(data)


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
