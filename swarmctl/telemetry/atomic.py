"""Write a small file atomically: readers (and a crash) see the old content or the new, never half.

:func:`write_atomic` writes to a temporary file in the target's directory, flushes
and ``fsync``\\ s it, renames it over the target with :func:`os.replace` (atomic on
POSIX within one file system) and ``fsync``\\ s the directory so the rename itself
survives a power cut. On any error the temporary file is removed and the target is
left as it was. Used for the flight summary JSON, the one file of a flight that
must never be lost or torn.
"""

from __future__ import annotations

import contextlib
import errno
import os
import secrets
from pathlib import Path

__all__ = ["write_atomic"]

# fsync of a directory is refused by some file systems; the data itself is synced by then
_DIR_FSYNC_UNSUPPORTED = {errno.EINVAL, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EBADF}


def write_atomic(path: str | Path, data: bytes) -> Path:
    """Replace ``path`` with ``data`` atomically; raises :class:`OSError` (target untouched)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = _create_temp(p)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, p)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    _fsync_directory(p.parent)
    return p


def _create_temp(p: Path) -> tuple[int, str]:
    # os.open with 0o666 honours the umask, so the result has the permissions of a plain
    # write (tempfile.mkstemp would make it owner-only)
    for _ in range(100):
        tmp = str(p.parent / f".{p.name}.{secrets.token_hex(4)}.tmp")
        try:
            return os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0),
                           0o666), tmp
        except FileExistsError:
            continue
    raise FileExistsError(errno.EEXIST, "no free temporary file name", str(p.parent))


def _fsync_directory(directory: Path) -> None:
    if not hasattr(os, "O_DIRECTORY"):  # Windows: a rename cannot be synced this way
        return
    fd = os.open(directory, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    except OSError as err:
        if err.errno not in _DIR_FSYNC_UNSUPPORTED:
            raise
    finally:
        os.close(fd)
