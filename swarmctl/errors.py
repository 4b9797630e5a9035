"""Exception root for swarmctl; one subclass per layer, carrying the data that explains it."""

from __future__ import annotations

__all__ = [
    "FileError",
    "LinkError",
    "MissionError",
    "ParamsError",
    "SwarmctlError",
    "UserError",
]


class SwarmctlError(Exception):
    """Root of every error swarmctl raises on purpose."""


class UserError(SwarmctlError):
    """A mistake in what the user gave (a file, an option, a value).

    The CLI prints ``str(err)`` as one line and exits with code 2; no traceback.
    """


class ParamsError(UserError, ValueError):
    """Invalid flocking parameters (negative radius, d_min >= range, M <= 0, ...)."""


# A safety net under the one-line rule: whatever a message quotes, it stays one short line.
# (Values are cut to about 60 characters where they are quoted, swarmctl.schema.clip.)
_MAX_FIELD = 120
_MAX_REASON = 300
_MAX_SOURCE = 160


def one_line(text: str, limit: int, *, keep_end: bool = False) -> str:
    """``text`` on one line (control characters as spaces), cut to ``limit`` characters
    with an ellipsis; ``keep_end`` keeps the tail (a path's file name) instead of the head."""
    if len(text) > 4 * limit:  # never scan a 50 MB value to print 60 characters of it
        text = text[-4 * limit:] if keep_end else text[: 4 * limit]
        cut = True
    else:
        cut = False
    flat = "".join(c if c.isprintable() else " " for c in text)
    if len(flat) > limit or cut:
        return "…" + flat[-(limit - 1):] if keep_end else flat[: limit - 1] + "…"
    return flat


class MissionError(UserError):
    """A mission or world file that does not validate. ``field`` names the offending key path."""

    def __init__(self, field: str, reason: str, source: str | None = None) -> None:
        self.field = one_line(field, _MAX_FIELD)
        self.reason = one_line(reason, _MAX_REASON)
        self.source = None if source is None else one_line(source, _MAX_SOURCE, keep_end=True)
        where = f"{self.source}: " if self.source else ""
        super().__init__(f"{where}{self.field}: {self.reason}")


class FileError(MissionError):
    """A file refused before its content is parsed: missing, not a regular file, too large,
    not UTF-8 text (``swarmctl.files``). Printed as ``PATH: reason``; ``field`` is "file"."""

    def __init__(self, path: str, reason: str) -> None:
        super().__init__("file", reason, path)
        self.path = path
        Exception.__init__(self, f"{self.source}: {self.reason}")


class LinkError(SwarmctlError):
    """A MAVLink link could not be opened or failed; ``system_id`` set when one vehicle is concerned."""

    def __init__(self, message: str, system_id: int | None = None) -> None:
        self.system_id = system_id
        super().__init__(message if system_id is None else f"vehicle {system_id}: {message}")
