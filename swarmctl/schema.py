"""Typed, path-tracking access to one mapping of a parsed YAML document.

The small vocabulary every swarmctl YAML file is read with: mission files
(``swarmctl.mission``), experiment files (``swarmctl.experiment.spec``) and the
SITL's world/config files (``sitl_sim.config``). A :class:`Section` fetches a key
as a number / integer / string / bool / choice / list with range checks and,
once read, rejects any key nobody asked for (suggesting the closest known one).
Every failure is a :class:`~swarmctl.errors.MissionError` naming the full field
path (``vehicles[2].system_id``) and the file, so a CLI prints one line; a quoted
value is cut to about 60 characters (:func:`clip`). The ``MAX_*`` bounds are the
physical limits the mission, experiment and SITL schemas share (docs/mission-format.md,
"Files and limits").
"""

from __future__ import annotations

import difflib
import math
import reprlib
from collections.abc import Iterable, Mapping, Sequence
from typing import Any, NoReturn, TypeVar

from swarmctl.errors import MissionError

__all__ = [
    "MAX_ACCEL_M_S2",
    "MAX_COUNT",
    "MAX_DISTANCE_M",
    "MAX_FRAMES",
    "MAX_LATENCY_MS",
    "MAX_RATE_HZ",
    "MAX_SPEED_M_S",
    "MAX_TIME_S",
    "MISSING",
    "Section",
    "check_integer",
    "check_number",
    "check_sequence",
    "check_vector3",
    "clip",
    "describe",
    "fail",
    "show",
    "suggestion",
]

T = TypeVar("T")

# Physical upper bounds shared by the schemas (a value beyond one is a typo, or an attack on
# the arithmetic: 1e308 m/s overflows to inf in the first product).
MAX_SPEED_M_S = 100.0          # speeds: multicopters fly well below 100 m/s
MAX_ACCEL_M_S2 = 100.0         # accelerations and decelerations: ~10 g
MAX_DISTANCE_M = 100_000.0     # positions, sizes, ranges, radii: 100 km
MAX_TIME_S = 86_400.0          # timeouts, delays, fault times, correlation times: one day
MAX_LATENCY_MS = 60_000.0      # link latency and jitter: one minute
MAX_RATE_HZ = 1000.0           # loop, stream and sensor rates: 1 kHz
MAX_COUNT = 1000               # vehicles per template, neighbours, weights' scale
MAX_FRAMES = 10_000_000        # fast-time frames (a cap, a start frame)

CLIP = 60                      # characters of a bad value quoted in a message


def clip(text: str, limit: int = CLIP) -> str:
    """``text`` cut to ``limit`` characters with an ellipsis, so an error quoting a 50 MB
    value stays one short line."""
    if len(text) <= limit:
        return text
    return text[: limit - 1] + "…"


def show(value: Any) -> str:
    """repr(value), cut to about 60 characters without building the whole repr of a huge
    value; a huge integer is described by its size (Python refuses to print integers of
    more than 4300 digits)."""
    if isinstance(value, int) and not isinstance(value, bool) and value.bit_length() > 200:
        return f"an integer of about {int(value.bit_length() * 0.30103) + 1} digits"
    try:
        return clip(_REPR.repr(value))
    except ValueError:  # a huge integer inside a list
        return f"a {type(value).__name__}"


_REPR = reprlib.Repr()
_REPR.maxstring = CLIP
_REPR.maxother = CLIP
_REPR.maxlong = 40
_REPR.maxlevel = 3
_REPR.maxlist = _REPR.maxtuple = _REPR.maxdict = _REPR.maxset = 6


class _Missing:
    def __repr__(self) -> str:
        return "MISSING"


MISSING: Any = _Missing()


def describe(value: Any) -> str:
    """A short name for a value's YAML type, for 'expected X, got Y' messages."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return f"a boolean ({str(value).lower()})"
    if isinstance(value, int | float):
        return f"a number ({show(value)})"
    if isinstance(value, str):
        return f"a string ({show(value)})"
    if isinstance(value, Mapping):
        return "a mapping"
    if isinstance(value, Sequence):
        return "a list"
    return type(value).__name__


def fail(field: str, reason: str, source: str | None) -> NoReturn:
    raise MissionError(field, reason, source)


class Section:
    """One mapping of the document, read key by key; ``finish()`` rejects leftovers."""

    def __init__(self, data: Any, path: str, source: str | None) -> None:
        if not isinstance(data, Mapping):
            fail(path or "mission", f"expected a mapping, got {describe(data)}", source)
        for key in data:
            if not isinstance(key, str):
                fail(_join(path, str(key)), "keys must be strings", source)
        self.data: Mapping[str, Any] = data
        self.path = path
        self.source = source
        self._seen: set[str] = set()

    # --- plumbing -------------------------------------------------------------
    def field(self, key: str) -> str:
        return _join(self.path, key)

    def fail(self, key: str, reason: str) -> NoReturn:
        fail(self.field(key), reason, self.source)

    def has(self, key: str) -> bool:
        self._seen.add(key)
        return key in self.data and self.data[key] is not None

    def raw(self, key: str, default: Any = MISSING) -> Any:
        """The value as parsed; a missing key (or null) gives ``default`` or an error."""
        self._seen.add(key)
        value = self.data.get(key)
        if value is None:
            if default is MISSING:
                self.fail(key, "required")
            return default
        return value

    def section(self, key: str, *, required: bool = False) -> Section | None:
        value = self.raw(key, MISSING if required else None)
        if value is None:
            return None
        return Section(value, self.field(key), self.source)

    def only(self, known: Sequence[str]) -> None:
        """Reject unknown keys up front, so a misspelt key is reported as such rather
        than as the required key it was meant to be."""
        for key in self.data:
            if key not in known:
                self.fail(key, f"unknown key{suggestion(key, known)}")

    def finish(self, known_extra: Sequence[str] = ()) -> None:
        """Reject keys that were never read, suggesting the closest known key."""
        known = self._seen | set(known_extra)
        for key in self.data:
            if key in known:
                continue
            hint = suggestion(key, known)
            self.fail(key, f"unknown key{hint}")

    # --- typed getters ------------------------------------------------------------
    def number(
        self,
        key: str,
        default: Any = MISSING,
        *,
        minimum: float | None = None,
        maximum: float | None = None,
        exclusive_minimum: bool = False,
    ) -> float:
        value = self.raw(key, default)
        return check_number(
            value,
            self.field(key),
            self.source,
            minimum=minimum,
            maximum=maximum,
            exclusive_minimum=exclusive_minimum,
        )

    def optional_number(
        self,
        key: str,
        *,
        minimum: float | None = None,
        maximum: float | None = None,
        exclusive_minimum: bool = False,
    ) -> float | None:
        if not self.has(key):
            return None
        return self.number(
            key, minimum=minimum, maximum=maximum, exclusive_minimum=exclusive_minimum
        )

    def integer(
        self,
        key: str,
        default: Any = MISSING,
        *,
        minimum: int | None = None,
        maximum: int | None = None,
    ) -> int:
        value = self.raw(key, default)
        return check_integer(value, self.field(key), self.source, minimum=minimum, maximum=maximum)

    def optional_integer(
        self, key: str, *, minimum: int | None = None, maximum: int | None = None
    ) -> int | None:
        return self.integer(key, minimum=minimum, maximum=maximum) if self.has(key) else None

    def string(self, key: str, default: Any = MISSING, *, non_empty: bool = True) -> str:
        value = self.raw(key, default)
        if not isinstance(value, str):
            self.fail(key, f"expected a string, got {describe(value)}{_quote_hint(value)}")
        if non_empty and not value.strip():
            self.fail(key, "must not be empty")
        return value

    def boolean(self, key: str, default: Any = MISSING) -> bool:
        value = self.raw(key, default)
        if not isinstance(value, bool):
            self.fail(key, f"expected true or false, got {describe(value)}")
        return value

    def choice(self, key: str, choices: Sequence[str], default: Any = MISSING) -> str:
        value = self.raw(key, default)
        if not isinstance(value, str) or value not in choices:
            options = ", ".join(repr(c) for c in choices)
            self.fail(key, f"expected one of {options}, got {describe(value)}"
                      f"{_quote_hint(value)}")
        return value

    def sequence(self, key: str, default: Any = MISSING) -> Sequence[Any]:
        value = self.raw(key, default)
        if not isinstance(value, Sequence) or isinstance(value, str | bytes):
            self.fail(key, f"expected a list, got {describe(value)}")
        return value

    def vector3(
        self, key: str, default: Any = MISSING, *, allow_two: bool = False
    ) -> tuple[float, float, float]:
        """A list of three numbers; with ``allow_two`` also ``[a, b]``, read as ``[a, b, 0]``."""
        value = self.raw(key, default)
        return check_vector3(value, self.field(key), self.source, allow_two=allow_two)


def check_number(
    value: Any,
    field: str,
    source: str | None,
    *,
    minimum: float | None = None,
    maximum: float | None = None,
    exclusive_minimum: bool = False,
) -> float:
    # bool is an int in Python; `true` where a number belongs is a mistake.
    if isinstance(value, bool) or not isinstance(value, int | float):
        fail(field, f"expected a number, got {describe(value)}", source)
    try:
        number = float(value)
    except OverflowError:  # an integer beyond 1.8e308
        number = math.inf if value > 0 else -math.inf
    if not math.isfinite(number):
        fail(field, f"must be finite, got {show(value)}", source)
    if minimum is not None:
        if exclusive_minimum and number <= minimum:
            fail(field, f"must be greater than {minimum:g}, got {number:g}", source)
        if not exclusive_minimum and number < minimum:
            fail(field, f"must be at least {minimum:g}, got {number:g}", source)
    if maximum is not None and number > maximum:
        fail(field, f"must be at most {maximum:g}, got {number:g}", source)
    return number


def check_integer(
    value: Any,
    field: str,
    source: str | None,
    *,
    minimum: int | None = None,
    maximum: int | None = None,
) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        fail(field, f"expected an integer, got {describe(value)}", source)
    if minimum is not None and value < minimum:
        fail(field, f"must be at least {minimum}, got {show(value)}", source)
    if maximum is not None and value > maximum:
        fail(field, f"must be at most {maximum}, got {show(value)}", source)
    return int(value)


def check_sequence(value: Any, field: str, source: str | None) -> Sequence[Any]:
    if not isinstance(value, Sequence) or isinstance(value, str | bytes):
        fail(field, f"expected a list, got {describe(value)}", source)
    return value


def check_vector3(
    value: Any, field: str, source: str | None, *, allow_two: bool = False
) -> tuple[float, float, float]:
    """Three finite numbers from a list of three (or, with ``allow_two``, two: the
    third is then 0, as for a north/east position on the ground)."""
    lengths = (2, 3) if allow_two else (3,)
    is_list = isinstance(value, Sequence) and not isinstance(value, str | bytes)
    if not is_list or len(value) not in lengths:
        got = f"a list of {len(value)}" if is_list else describe(value)
        fail(field, f"expected a list of {' or '.join(map(str, lengths))} numbers, got {got}", source)
    numbers = [check_number(x, f"{field}[{i}]", source) for i, x in enumerate(value)]
    numbers += [0.0] * (3 - len(numbers))
    return numbers[0], numbers[1], numbers[2]


def suggestion(word: str, known: Iterable[str]) -> str:
    """' (did you mean 'x'?)' for the closest known word, or ''."""
    options = sorted(known)
    if len(word) > 4 * CLIP:  # no known key is that long; do not index a huge one
        return ""
    close = difflib.get_close_matches(word, options, n=1, cutoff=0.6)
    if not close:
        # Abbreviations ("loss" for "loss_fraction") score low on similarity.
        close = [k for k in options if k.startswith(word) or word.startswith(k)][:1]
    return f" (did you mean '{close[0]}'?)" if close else ""


def _quote_hint(value: Any) -> str:
    # YAML 1.1 reads yes/no/on/off as booleans and 1e3 as a number
    return "; put it in quotes if you meant the text" if isinstance(value, bool | int | float) else ""


def _join(path: str, key: str) -> str:
    if len(key) > CLIP or not key.isprintable() or not key.strip() or key != key.strip():
        key = show(key)  # a key with a newline or odd spaces must not break the one line
    return f"{path}.{key}" if path else key
