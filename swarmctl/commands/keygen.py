"""``swarmctl keygen PATH [--force]``: write a new MAVLink 2 signing key file.

The key is 32 random bytes (``secrets.token_bytes``) written as 64 hex digits and a
newline, the form missions (``vehicles[].signing_key_file``), the bundled SITL
(``signing_key_file``) and MAVProxy's ``signing setup`` read. The file is created
owner-only (mode 0600); an existing file (or a symlink) is never overwritten unless
``--force``, and then it is replaced whole (a new file renamed over it), so no one
who could read the old file can read the new key through it. The key itself is
never printed.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import secrets
from pathlib import Path

from swarmctl.errors import UserError

__all__ = ["add_arguments", "run", "write_key"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("path", help="the key file to create (64 hex digits, mode 0600)")
    parser.add_argument("--force", action="store_true", help="replace the file if it exists")


def run(args: argparse.Namespace) -> int:
    path = write_key(Path(args.path), force=args.force)
    print(f"wrote a new MAVLink 2 signing key to {path} (mode 0600); name it in the mission as\n"
          f"  signing_key_file: {path.resolve()}\n"
          "for every vehicle, and set the same key on the vehicles (PX4: MAV_SIGN_CFG and the key "
          "over MAVLink; ArduPilot/MAVProxy: `signing setup`)")
    return 0


def write_key(path: Path, *, force: bool = False) -> Path:
    """Write 32 random bytes as hex to ``path`` (mode 0600); UserError if it exists (unless
    ``force``) or cannot be written."""
    text = (secrets.token_bytes(32).hex() + "\n").encode("ascii")
    if not force:
        try:
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0), 0o600)
        except FileExistsError:
            raise UserError(f"{path} exists; not overwritten (use --force to replace it)") from None
        except OSError as err:
            raise UserError(f"cannot create {path}: {err.strerror or err}") from None
        _write_all(fd, text, path)
        return path
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except OSError as err:
        raise UserError(f"cannot create a file in {path.parent}: {err.strerror or err}") from None
    try:
        _write_all(fd, text, path)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    return path


def _write_all(fd: int, data: bytes, path: Path) -> None:
    try:
        os.fchmod(fd, 0o600)  # whatever the umask: owner read/write only
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view):]
        os.fsync(fd)
    except OSError as err:
        raise UserError(f"cannot write {path}: {err.strerror or err}") from None
    finally:
        os.close(fd)
