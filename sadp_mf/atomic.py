"""Atomic file writes: a temporary file in the target directory, fsync, then rename over the final name.

A crash at any moment leaves either the old file or the new one under the final name, never a half-written one.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path


def atomic_write(path: str | Path, write: Callable[[str], None]) -> Path:
    """Call ``write(tmp_path)`` to produce the file, then move it to ``path`` atomically."""
    path = Path(path)
    tmp = None
    try:  # a KeyboardInterrupt (Ctrl-C, or SIGTERM through the CLI's handler) at any point removes the file
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        os.close(fd)
        os.chmod(tmp, 0o666 & ~_umask())  # the mode of a file written plainly (mkstemp makes it 0600)
        write(tmp)
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if tmp is not None:
            Path(tmp).unlink(missing_ok=True)
        raise
    return path


def _umask() -> int:
    mask = os.umask(0o22)  # read by setting; restored at once
    os.umask(mask)
    return mask
