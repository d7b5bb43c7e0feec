"""Atomic file writes: a temporary file in the target directory, fsync, then rename over the final name.

A crash at any moment leaves either the old file or the new one under the final name, never a half-written one.
"""

from __future__ import annotations

import os
import secrets
from collections.abc import Callable
from pathlib import Path


def atomic_write(path: str | Path, write: Callable[[str], None]) -> Path:
    """Call ``write(tmp_path)`` to produce the file, then move it to ``path`` atomically."""
    path = Path(path)
    tmp = None
    try:  # a KeyboardInterrupt (Ctrl-C, or SIGTERM through the CLI's handler) at any point removes the file
        for _ in range(100):
            # named before it exists (tempfile.mkstemp names it only after creating it, so that an interrupt in
            # between left the file behind); the umask applies, as to a file written plainly
            tmp = str(path.parent / f".{path.name}.{secrets.token_hex(6)}.tmp")
            try:
                os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
                break
            except FileExistsError:  # another writer's: not ours to remove
                tmp = None
        else:
            raise FileExistsError(f"{path}: no free temporary name beside it")
        write(tmp)
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if tmp is not None:
            Path(tmp).unlink(missing_ok=True)
        raise
    return path
