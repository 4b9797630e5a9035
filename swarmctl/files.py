"""Reading the files a user gives: bounded, regular files only, strict UTF-8, bounded nesting.

Every file swarmctl and sitl_sim read (missions, experiment files, SITL configs, signing
keys and passwords, SITL parameter files, results, traces) comes through here:

- only a **regular file** is read: a FIFO, a device (``/dev/zero``), a directory or a
  socket is refused without blocking (``stat`` first, then ``open`` with ``O_NONBLOCK``
  and ``fstat`` of the opened descriptor, so a FIFO swapped in between cannot hang us);
- a file larger than its kind's limit is refused before it is read, and at most
  limit + 1 bytes are ever read, so a file that grows meanwhile cannot exceed it;
- text is **strict UTF-8**; a UTF-8 byte-order mark is accepted and dropped (Windows
  editors write one); UTF-16/UTF-32, legacy 8-bit encodings (latin-1) and binary data
  are refused, saying which;
- a YAML document is parsed with a SafeLoader that refuses duplicate keys and nesting
  deeper than :data:`MAX_DEPTH` (also through aliases, and recursive aliases), and a
  JSON document nested deeper is refused too, so nothing recurses without bound.

Every refusal is one :class:`~swarmctl.errors.FileError` (a ``MissionError`` with
field ``file``) printed as ``PATH: reason``, e.g.
``mission.yaml: not a regular file (a FIFO)`` or
``big.yaml: 52.4 MB, more than the 4 MiB a mission file may have``; YAML mistakes are
``MissionError("yaml", "line L, column C: ...")``. The CLIs print it and exit 2.
"""

from __future__ import annotations

import codecs
import json
import os
import re
import stat
from collections.abc import Hashable
from pathlib import Path
from typing import Any

import yaml

from swarmctl.errors import FileError, MissionError
from swarmctl.schema import show

__all__ = [
    "KEY_LIMIT",
    "MAX_DEPTH",
    "PARAMS_LIMIT",
    "RESULTS_LIMIT",
    "TRACE_LIMIT",
    "YAML_LIMIT",
    "check_regular_file",
    "decode_text",
    "parse_json",
    "parse_yaml",
    "read_bytes_bounded",
    "read_text_bounded",
    "read_yaml_bounded",
]

MiB = 1 << 20
YAML_LIMIT = 4 * MiB          # mission, experiment and SITL config files (YAML/JSON)
KEY_LIMIT = 1024              # a signing key or password file: 64 hex digits or a passphrase
PARAMS_LIMIT = 1 * MiB        # a SITL parameter file (vehicle<id>.parm: a few hundred lines)
RESULTS_LIMIT = 256 * MiB     # an experiment results JSON file
TRACE_LIMIT = 4096 * MiB      # a trace .npz: a streamed flight recording grows ~1 MB/s at 250 vehicles
MAX_DEPTH = 64                # mappings and lists nested in one YAML/JSON document

_KINDS = (
    (stat.S_ISDIR, "a directory"),
    (stat.S_ISFIFO, "a FIFO"),
    (stat.S_ISCHR, "a character device"),
    (stat.S_ISBLK, "a block device"),
    (stat.S_ISSOCK, "a socket"),
)


def _kind(mode: int) -> str:
    return next((name for test, name in _KINDS if test(mode)), "not a file")


def _size(n: int) -> str:
    for unit, scale in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= scale:
            return f"{n / scale:.1f} {unit}"
    return f"{n} bytes"


def _limit(n: int) -> str:
    if n % (1024 * MiB) == 0:
        return f"{n // (1024 * MiB)} GiB"
    if n % MiB == 0:
        return f"{n // MiB} MiB"
    if n % 1024 == 0:
        return f"{n // 1024} KiB"
    return f"{n} bytes"


def _a(what: str) -> str:
    return ("an " if what[:1].lower() in "aeiou" else "a ") + what


def _too_big(path: str, size: int, limit: int, what: str) -> FileError:
    return FileError(path, f"{_size(size)}, more than the {_limit(limit)} {_a(what)} may have")


def _open_checked(path: str | Path, limit_bytes: int, what: str) -> int:
    """An fd open on ``path``, a regular file of at most ``limit_bytes`` (else FileError)."""
    src = str(path)
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise FileError(src, f"no such {what}") from None
    except (OSError, ValueError) as err:  # ValueError: a NUL in the path
        raise FileError(src, f"cannot read: {_reason(err)}") from None
    if not stat.S_ISREG(st.st_mode):
        raise FileError(src, f"not a regular file ({_kind(st.st_mode)})")
    if st.st_size > limit_bytes:
        raise _too_big(src, st.st_size, limit_bytes, what)
    # O_NONBLOCK: opening a FIFO that was swapped in since the stat returns at once
    flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0)
    flags |= getattr(os, "O_NOCTTY", 0)
    try:
        fd = os.open(path, flags)
    except FileNotFoundError:
        raise FileError(src, f"no such {what}") from None
    except OSError as err:
        raise FileError(src, f"cannot read: {_reason(err)}") from None
    try:
        st = os.fstat(fd)  # what was opened, which may not be what was stat'ed
        if not stat.S_ISREG(st.st_mode):
            raise FileError(src, f"not a regular file ({_kind(st.st_mode)})")
        if st.st_size > limit_bytes:
            raise _too_big(src, st.st_size, limit_bytes, what)
    except BaseException:
        os.close(fd)
        raise
    return fd


def check_regular_file(path: str | Path, *, limit_bytes: int, what: str) -> None:
    """Refuse (FileError) anything but a regular file of at most ``limit_bytes``, for a
    reader that opens the file itself afterwards (numpy's ``np.load``); never blocks."""
    os.close(_open_checked(path, limit_bytes, what))


def read_bytes_bounded(path: str | Path, *, limit_bytes: int, what: str) -> bytes:
    """The bytes of a regular file of at most ``limit_bytes``; else :class:`FileError`.

    ``what`` names the kind of file for the messages ("mission file", "signing key file").
    Never blocks on a FIFO or device, never reads more than ``limit_bytes`` + 1 bytes.
    """
    src = str(path)
    fd = _open_checked(path, limit_bytes, what)
    try:
        chunks: list[bytes] = []
        left = limit_bytes + 1
        while left > 0:
            try:
                chunk = os.read(fd, min(left, MiB))
            except OSError as err:
                raise FileError(src, f"cannot read: {_reason(err)}") from None
            if not chunk:
                break
            chunks.append(chunk)
            left -= len(chunk)
    finally:
        os.close(fd)
    data = b"".join(chunks)
    if len(data) > limit_bytes:  # it grew while we read it
        raise FileError(src, f"grew past the {_limit(limit_bytes)} {_a(what)} may have while it was read")
    return data


def read_text_bounded(path: str | Path, *, limit_bytes: int, what: str) -> str:
    """:func:`read_bytes_bounded`, decoded as strict UTF-8 (a UTF-8 BOM is dropped)."""
    return decode_text(read_bytes_bounded(path, limit_bytes=limit_bytes, what=what), str(path))


_WIDE_BOMS = (
    (codecs.BOM_UTF32_LE, "UTF-32"),  # before UTF-16 LE: it starts with the same two bytes
    (codecs.BOM_UTF32_BE, "UTF-32"),
    (codecs.BOM_UTF16_LE, "UTF-16"),
    (codecs.BOM_UTF16_BE, "UTF-16"),
)


def decode_text(data: bytes, source: str) -> str:
    """Strict UTF-8; the refusals say what the bytes look like instead."""
    if data.startswith(codecs.BOM_UTF8):
        data = data[len(codecs.BOM_UTF8):]
    for bom, name in _WIDE_BOMS:
        if data.startswith(bom):
            raise FileError(source, f"{name} text (it starts with a {name} byte-order mark); "
                            "save it as UTF-8")
    head = data[:65536]
    if b"\x00" in head:
        # ASCII in UTF-16 without a BOM: every other byte is NUL
        if len(head) >= 2 and (head[1::2].count(0) > len(head) // 4 or head[0::2].count(0) > len(head) // 4):
            raise FileError(source, "looks like UTF-16 text (NUL bytes between the characters); "
                            "save it as UTF-8")
        raise FileError(source, "binary data (NUL bytes), not a text file")
    try:
        return data.decode("utf-8", errors="strict")
    except UnicodeDecodeError as err:
        controls = sum(1 for b in head if b < 0x09 or 0x0E <= b < 0x20 or b == 0x7F)
        if controls * 20 > len(head):  # text has next to none
            raise FileError(source, "binary data (control bytes), not a text file") from None
        line = data.count(b"\n", 0, err.start) + 1
        raise FileError(source, f"not UTF-8 text (byte 0x{data[err.start]:02x} on line {line}; "
                        "latin-1 or another 8-bit encoding?); save it as UTF-8") from None


def _reason(err: Exception) -> str:
    if isinstance(err, OSError) and err.strerror:
        return err.strerror
    return str(err).splitlines()[0] if str(err) else type(err).__name__


# ------------------------------------------------------------------ YAML


class _DepthError(Exception):
    def __init__(self, mark: Any) -> None:
        self.mark = mark


class _DuplicateKeyError(Exception):
    """A mapping the strict loader refuses (a key given twice, or a list/mapping as a key)."""


class StrictLoader(yaml.SafeLoader):
    """SafeLoader that refuses duplicate keys and nesting deeper than ``MAX_DEPTH``."""

    max_depth = MAX_DEPTH

    def __init__(self, stream: Any) -> None:
        super().__init__(stream)
        self._depth = 0

    def compose_node(self, parent: Any, index: Any) -> Any:
        # the composer recurses once per level: stop before Python's recursion limit
        if self.check_event(yaml.MappingStartEvent, yaml.SequenceStartEvent):
            if self._depth >= self.max_depth:
                raise _DepthError(self.peek_event().start_mark)  # type: ignore[no-untyped-call]
            self._depth += 1
            try:
                return super().compose_node(parent, index)
            finally:
                self._depth -= 1
        return super().compose_node(parent, index)

    def construct_document(self, node: Any) -> Any:
        _check_node_depth(node, self.max_depth)  # aliases can nest deeper than the text
        return super().construct_document(node)

    def construct_yaml_int(self, node: Any) -> Any:
        try:
            return super().construct_yaml_int(node)
        except ValueError:  # more digits than Python converts (4300)
            raise yaml.constructor.ConstructorError(
                None, None, f"an integer of {len(str(node.value))} digits is too long", node.start_mark
            ) from None


def _construct_mapping(loader: StrictLoader, node: yaml.MappingNode) -> dict[Any, Any]:
    loader.flatten_mapping(node)
    out: dict[Any, Any] = {}
    for key_node, value_node in node.value:
        key = loader.construct_object(key_node, deep=True)
        if not isinstance(key, Hashable):
            raise _DuplicateKeyError(f"line {key_node.start_mark.line + 1}: a mapping key must "
                                     "be a plain value, not a list or mapping")
        if key in out:
            line = key_node.start_mark.line + 1
            raise _DuplicateKeyError(f"line {line}: key {show(key)} is given twice in this mapping")
        out[key] = loader.construct_object(value_node, deep=True)
    return out


StrictLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)
StrictLoader.add_constructor("tag:yaml.org,2002:int", StrictLoader.construct_yaml_int)
# YAML 1.2's floats without a dot (1e3, 1e308): PyYAML's YAML 1.1 reads them as strings, so
# `max_speed_m_s: 1e308` would be "a string" instead of a number beyond its bound.
StrictLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
    list("-+0123456789"),
)


def _check_node_depth(root: Any, limit: int) -> None:
    """Refuse a node graph nested deeper than ``limit`` collections, following aliases
    (a shared node is measured once) and refusing a cycle (a recursive alias); iterative."""
    depth: dict[int, int] = {}           # id(node) -> collections nested in it, itself included
    on_path: set[int] = set()
    stack: list[tuple[Any, bool]] = [(root, False)]
    while stack:
        node, done = stack.pop()
        if not isinstance(node, yaml.CollectionNode):
            continue
        key = id(node)
        if done:
            on_path.discard(key)
            children = _children(node)
            d = 1 + max((depth.get(id(c), 0) for c in children), default=0)
            if d > limit:
                raise _DepthError(node.start_mark)
            depth[key] = d
            continue
        if key in depth:
            continue
        if key in on_path:
            raise yaml.constructor.ConstructorError(
                None, None, "a recursive alias (a list or mapping that contains itself)", node.start_mark
            )
        on_path.add(key)
        stack.append((node, True))
        stack.extend((c, False) for c in _children(node) if isinstance(c, yaml.CollectionNode))


def _children(node: Any) -> list[Any]:
    if isinstance(node, yaml.MappingNode):
        return [n for pair in node.value for n in pair]
    return list(node.value)


def parse_yaml(text: str, source: str | None, *, field: str = "yaml") -> Any:
    """Parse YAML strictly: one-line ``MissionError(field, "line L, column C: ...")``."""
    try:
        return yaml.load(text, Loader=StrictLoader)  # a SafeLoader subclass
    except _DuplicateKeyError as err:
        raise MissionError(field, str(err), source) from None
    except _DepthError as err:
        where = f"line {err.mark.line + 1}, column {err.mark.column + 1}: " if err.mark is not None else ""
        deep = f"nested more than {MAX_DEPTH} lists/mappings deep"
        raise MissionError(field, f"{where}{deep}", source) from None
    except yaml.MarkedYAMLError as err:
        mark = err.problem_mark or err.context_mark
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark is not None else ""
        what = err.problem or err.context or "syntax error"
        raise MissionError(field, f"{where}not valid YAML: {what}", source) from None
    except yaml.YAMLError as err:
        raise MissionError(field, f"not valid YAML: {str(err).splitlines()[0]}", source) from None
    except RecursionError:  # a belt to the braces above
        raise MissionError(field, f"nested more than {MAX_DEPTH} lists/mappings deep", source) from None


def read_yaml_bounded(path: str | Path, *, what: str, limit_bytes: int = YAML_LIMIT) -> Any:
    """A YAML file read with :func:`read_text_bounded` and parsed with :func:`parse_yaml`."""
    return parse_yaml(read_text_bounded(path, limit_bytes=limit_bytes, what=what), str(path))


# ------------------------------------------------------------------ JSON


def parse_json(text: str, source: str) -> Any:
    """json.loads, refusing nesting deeper than ``MAX_DEPTH`` in one line."""
    try:
        data = json.loads(text)
    except RecursionError:
        raise FileError(source, f"not valid JSON: nested more than {MAX_DEPTH} lists/objects deep") from None
    except json.JSONDecodeError as err:
        raise FileError(source, f"not valid JSON (line {err.lineno}): {err.msg}") from None
    stack: list[tuple[Any, int]] = [(data, 1)] if isinstance(data, dict | list) else []
    while stack:
        node, d = stack.pop()
        children = node.values() if isinstance(node, dict) else node
        if d > MAX_DEPTH:
            raise FileError(source, f"not valid JSON: nested more than {MAX_DEPTH} lists/objects deep")
        stack.extend((c, d + 1) for c in children if isinstance(c, dict | list))
    return data
