"""Files that are either absent or whole: write to a temporary name in the same directory, fsync, rename.

atomic_write(Path("out/manifest.json"), lambda f: f.write(text))
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

__all__ = ["atomic_write"]


def atomic_write(path: Path, write) -> None:
    """Write ``path`` through ``write(file)`` into a temporary file of its directory, fsync, rename.

    The temporary file is ``.<name>.<random>.tmp``; it is removed when ``write`` raises. The result has the
    permissions a plain ``open(path, "w")`` would give it: those of the file it replaces, else 0o666 less the
    umask (``mkstemp`` alone would leave 0o600).
    """
    mode = _mode_for(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fchmod(f.fileno(), mode)
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    try:  # make the rename itself durable
        dfd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except OSError:  # pragma: no cover - directories cannot be fsynced on some platforms
        pass


def _mode_for(path: Path) -> int:
    """Permission bits for a new version of ``path``: the existing file's, else 0o666 less the umask."""
    try:
        return path.stat().st_mode & 0o7777
    except FileNotFoundError:
        umask = os.umask(0)
        os.umask(umask)
        return 0o666 & ~umask
