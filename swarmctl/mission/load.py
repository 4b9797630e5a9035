"""Reading a mission file from disk: YAML -> plain data -> :func:`parse_mission`.

This module owns file access and YAML: a missing or unreadable file, a syntax
error (with its line and column) and a key given twice in one mapping (which
PyYAML would otherwise silently keep the last of) all become a one-line
:class:`~swarmctl.errors.MissionError`.
"""

from __future__ import annotations

from collections.abc import Hashable
from pathlib import Path
from typing import Any

import yaml

from swarmctl.errors import MissionError
from swarmctl.mission.parse import parse_mission
from swarmctl.mission.schema import Mission

__all__ = ["load_mission", "read_yaml"]


class _StrictLoader(yaml.SafeLoader):
    """SafeLoader that refuses duplicate keys."""


def _construct_mapping(loader: _StrictLoader, node: yaml.MappingNode) -> dict[Any, Any]:
    loader.flatten_mapping(node)
    out: dict[Any, Any] = {}
    for key_node, value_node in node.value:
        key = loader.construct_object(key_node, deep=True)
        if not isinstance(key, Hashable):
            raise _DuplicateKeyError(f"line {key_node.start_mark.line + 1}: a mapping key must "
                                     "be a plain value, not a list or mapping")
        if key in out:
            line = key_node.start_mark.line + 1
            raise _DuplicateKeyError(f"line {line}: key {key!r} is given twice in this mapping")
        out[key] = loader.construct_object(value_node, deep=True)
    return out


class _DuplicateKeyError(Exception):
    """A mapping our strict loader refuses (duplicate or unhashable key)."""


_StrictLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)


def read_yaml(path: str | Path) -> Any:
    """Parse a YAML file strictly; errors are MissionError('yaml', ...) with the line."""
    src = str(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise MissionError("file", "not found", src) from None
    except IsADirectoryError:
        raise MissionError("file", "is a directory, not a mission file", src) from None
    except UnicodeDecodeError:
        raise MissionError("file", "is not UTF-8 text", src) from None
    except OSError as err:
        raise MissionError("file", f"cannot read: {err.strerror or err}", src) from None
    try:
        return yaml.load(text, Loader=_StrictLoader)  # a SafeLoader subclass
    except _DuplicateKeyError as err:
        raise MissionError("yaml", str(err), src) from None
    except yaml.MarkedYAMLError as err:
        mark = err.problem_mark or err.context_mark
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark is not None else ""
        what = err.problem or err.context or "syntax error"
        raise MissionError("yaml", f"{where}{what}", src) from None
    except yaml.YAMLError as err:
        raise MissionError("yaml", str(err).splitlines()[0], src) from None
    except RecursionError:
        raise MissionError("yaml", "nested too deeply", src) from None


def load_mission(path: str | Path) -> Mission:
    """Read and validate a mission file; raises MissionError naming the field and file."""
    data = read_yaml(path)
    if data is None:
        raise MissionError("file", "is empty", str(path))
    return parse_mission(data, path)
