"""Reading a mission file from disk: YAML -> plain data -> :func:`parse_mission`.

File access and YAML go through :mod:`swarmctl.files`: a missing file, anything but a
regular file (a FIFO, a device, a directory), a file over 4 MiB, text that is not
UTF-8, a syntax error (with its line and column), a key given twice in one mapping
(which PyYAML would otherwise silently keep the last of) and nesting deeper than 64
levels all become a one-line :class:`~swarmctl.errors.MissionError`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from swarmctl.errors import MissionError
from swarmctl.files import YAML_LIMIT, read_yaml_bounded
from swarmctl.mission.parse import parse_mission
from swarmctl.mission.schema import Mission

__all__ = ["load_mission", "read_yaml"]


def read_yaml(path: str | Path) -> Any:
    """Parse a mission YAML file strictly; errors are one-line MissionErrors
    (``file``: the file itself, ``yaml``: its syntax, with the line)."""
    return read_yaml_bounded(path, what="mission file", limit_bytes=YAML_LIMIT)


def load_mission(path: str | Path) -> Mission:
    """Read and validate a mission file; raises MissionError naming the field and file."""
    data = read_yaml(path)
    if data is None:
        raise MissionError("file", "is empty", str(path))
    return parse_mission(data, path)
