"""Output directories: checked before any work starts, and a manifest of the files the project wrote in them.

``--force`` removes only the files listed in DIR/.sadp-mf-manifest.json (written before the files themselves,
so a run killed at any moment has every file it may have written listed), never a file a user put there. A
file named like an output that the manifest does not list is refused instead of overwritten.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Iterable
from pathlib import Path

from sadp_mf.atomic import atomic_write
from sadp_mf.errors import UserError

MANIFEST = ".sadp-mf-manifest.json"
FORMAT = "sadp-mf-manifest-1"


def _reason(e: OSError) -> str:
    return e.strerror or type(e).__name__


def check_writable_dir(directory: Path, what: str) -> None:
    """Create ``directory`` (and its parents) if needed and check a file can be written in it.

    Raises:
        UserError: naming ``what`` (e.g. ``--out DIR``) and why: a parent is a file, it is a file, permission
            denied, a read-only file system.
    """
    directory = Path(directory)
    if directory.exists() and not directory.is_dir():
        raise UserError(f"{what}: {directory} exists and is not a directory")
    for parent in directory.parents:
        if parent.exists():
            if not parent.is_dir():
                raise UserError(f"{what}: {parent} is a file, so {directory} cannot be created under it")
            break
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UserError(f"{what}: {directory} cannot be created ({_reason(e)})") from None
    try:
        fd, probe = tempfile.mkstemp(dir=directory, prefix=".sadp-mf-write-test.")
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise UserError(f"{what}: {directory} is not writable ({_reason(e)})") from None


def check_free_space(directory: Path, need: int, what: str) -> None:
    """Refuse to start writing ``need`` bytes (an estimate with a margin) where there is less free: h5py
    crashed, or raised from its temporary file, on a full disk."""
    try:
        free = shutil.disk_usage(directory).free
    except OSError:
        return  # unknown: the write itself will tell
    if free < need:
        raise UserError(f"{what}: {free} bytes free in {directory}, the file needs about {need}; free some space first")


class Manifest:
    """The files (paths relative to the directory) that sadp-mf wrote, or is about to write, in a directory."""

    def __init__(self, directory: Path, files: Iterable[str] = ()):
        self.directory = Path(directory)
        self.files: set[str] = set(files)

    @property
    def path(self) -> Path:
        return self.directory / MANIFEST

    @classmethod
    def load(cls, directory: Path) -> Manifest:
        """The directory's manifest (empty if it has none); an unreadable one is refused."""
        path = Path(directory) / MANIFEST
        if not path.is_file():
            return cls(directory)
        try:
            raw = json.loads(path.read_text(encoding="utf-8"))
            if not isinstance(raw, dict) or raw.get("format") != FORMAT or not isinstance(raw.get("files"), list):
                raise ValueError("not a sadp-mf manifest")
            files = [f for f in raw["files"] if isinstance(f, str) and _inside(f)]
        except (OSError, UnicodeDecodeError, ValueError) as e:
            raise UserError(f"{path}: unreadable manifest ({e}); remove the directory by hand") from None
        return cls(directory, files)

    def owns(self, name: str) -> bool:
        return name in self.files

    def add(self, names: Iterable[str]) -> None:
        """Record ``names`` (before they are written), rewriting the manifest atomically if any is new."""
        new = set(names) - self.files
        if not new:
            return
        self.files |= new
        text = json.dumps({"format": FORMAT, "files": sorted(self.files)}, indent=1)
        atomic_write(self.path, lambda tmp: Path(tmp).write_text(text, encoding="utf-8"))

    def foreign(self, names: Iterable[str]) -> list[str]:
        """Those of ``names`` that exist in the directory but that the manifest does not list: a user's files."""
        return sorted(n for n in names if (self.directory / n).exists() and not self.owns(n))

    def remove_owned(self, keep: Iterable[Path] = ()) -> None:
        """Delete every listed file (not ``keep``), then the listed directories left empty; a user's file stays."""
        keep = {Path(k).resolve() for k in keep}
        dirs = []
        for name in sorted(self.files):
            target = self.directory / name
            if target.resolve() in keep:
                continue
            if target.is_dir() and not target.is_symlink():
                dirs.append(target)
            elif target.exists() or target.is_symlink():
                target.unlink()
        for d in sorted(dirs, key=lambda p: len(p.parts), reverse=True):
            try:
                d.rmdir()  # only if empty: a user's file inside keeps it
            except OSError:
                pass

    def remove_stray_temporaries(self, names: Iterable[str]) -> None:
        """Delete atomic_write's leftovers (``.NAME.*.tmp``) of ``names``, e.g. after a kill -9 mid-write."""
        for name in names:
            target = self.directory / name
            if target.parent.is_dir():
                for tmp in target.parent.glob(f".{target.name}.*.tmp"):
                    tmp.unlink(missing_ok=True)


def _inside(name: str) -> bool:
    p = Path(name)
    return not p.is_absolute() and ".." not in p.parts and name not in ("", ".")
