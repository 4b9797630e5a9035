"""Exception root for swarmctl; one subclass per layer, carrying the data that explains it."""

from __future__ import annotations

__all__ = [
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


class MissionError(UserError):
    """A mission or world file that does not validate. ``field`` names the offending key path."""

    def __init__(self, field: str, reason: str, source: str | None = None) -> None:
        self.field = field
        self.reason = reason
        self.source = source
        where = f"{source}: " if source else ""
        super().__init__(f"{where}{field}: {reason}")


class LinkError(SwarmctlError):
    """A MAVLink link could not be opened or failed; ``system_id`` set when one vehicle is concerned."""

    def __init__(self, message: str, system_id: int | None = None) -> None:
        self.system_id = system_id
        super().__init__(message if system_id is None else f"vehicle {system_id}: {message}")
