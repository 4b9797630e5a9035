"""The per-tick trace format: one flight or one episode, states and per-rule terms.

Written by fast-time experiments and by the flight recorder of ``swarmctl fly``,
read by ``swarmctl plot``. Stored as a compressed ``.npz`` that any numpy user can
read without swarmctl, in one of two layouts (``format_version``):

1. :meth:`Trace.save` (experiments): one array per key (``time_s``, ``position``,
   ``velocity``, ``active``, ``target``, ``weight_<rule>``, ``vector_<rule>``).
2. Streamed (the flight recorder, which writes ticks as they come and never holds
   the flight in memory): the same per-tick arrays as the fields of one record per
   tick, every record in the raw member ``ticks`` (no ``.npy`` header: its length is
   not known when it starts), with ``tick_dtype`` (an empty array of the record
   dtype, :func:`tick_dtype`) and ``tick_count``::

       z = np.load("flight.trace.npz")
       ticks = np.frombuffer(z["ticks"], dtype=z["tick_dtype"].dtype)
       ticks["position"]            # (T, N, D), as in layout 1

Both layouts have ``obstacle_points``, ``vehicle_ids`` and ``units``;
:meth:`Trace.load` reads either.
"""

from __future__ import annotations

import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from swarmctl.errors import UserError
from swarmctl.files import TRACE_LIMIT, check_regular_file

__all__ = ["RULES", "STREAMED_FORMAT_VERSION", "Trace", "tick_dtype"]

RULES: tuple[str, ...] = ("separation", "avoidance", "migration", "alignment", "cohesion")
_FORMAT_VERSION = 1
STREAMED_FORMAT_VERSION = 2
_READ_BYTES = 1 << 22  # a streamed trace is read back in pieces of this size


def tick_dtype(n: int, d: int) -> np.dtype[np.void]:
    """One tick's record in a streamed trace: N vehicles in D dimensions."""
    fields: list[tuple[str, str, tuple[int, ...]]] = [
        ("time_s", "<f8", ()),
        ("position", "<f8", (n, d)),
        ("velocity", "<f8", (n, d)),
        ("active", "?", (n,)),
        ("target", "<f8", (d,)),
    ]
    fields += [(f"weight_{r}", "<f8", (n,)) for r in RULES]
    fields += [(f"vector_{r}", "<f8", (n, d)) for r in RULES]
    return np.dtype(fields)


@dataclass
class Trace:
    """Arrays over T ticks and N vehicles in D dimensions (2 or 3)."""

    time_s: NDArray[np.float64]                      # (T,)
    position: NDArray[np.float64]                    # (T, N, D)
    velocity: NDArray[np.float64]                    # (T, N, D)
    active: NDArray[np.bool_]                        # (T, N)
    weights: dict[str, NDArray[np.float64]]          # rule -> (T, N)
    vectors: dict[str, NDArray[np.float64]]          # rule -> (T, N, D)
    target: NDArray[np.float64]                      # (T, D), NaN when there is none
    obstacle_points: NDArray[np.float64] = field(
        default_factory=lambda: np.zeros((0, 2))
    )                                                # (K, 2)
    vehicle_ids: tuple[str, ...] = ()
    units: str = "m"                                 # "m" or "unit" (paper units)

    def __post_init__(self) -> None:
        t = self.time_s.shape[0]
        if self.position.ndim != 3 or self.position.shape[0] != t:
            raise ValueError(f"position must be (T, N, D) with T={t}, got {self.position.shape}")
        n = self.position.shape[1]
        if not self.vehicle_ids:
            self.vehicle_ids = tuple(str(i) for i in range(n))
        if len(self.vehicle_ids) != n:
            raise ValueError(f"vehicle_ids has {len(self.vehicle_ids)} names for {n} vehicles")
        missing = [r for r in RULES if r not in self.weights or r not in self.vectors]
        if missing:
            raise ValueError(f"trace lacks rules {missing}")

    @property
    def ticks(self) -> int:
        return int(self.time_s.shape[0])

    @property
    def vehicles(self) -> int:
        return int(self.position.shape[1])

    def save(self, path: str | Path) -> Path:
        p = Path(path)
        arrays: dict[str, NDArray[np.generic]] = {
            "format_version": np.array(_FORMAT_VERSION),
            "time_s": self.time_s,
            "position": self.position,
            "velocity": self.velocity,
            "active": self.active,
            "target": self.target,
            "obstacle_points": self.obstacle_points,
            "vehicle_ids": np.array(self.vehicle_ids, dtype=str),
            "units": np.array(self.units),
        }
        for r in RULES:
            arrays[f"weight_{r}"] = self.weights[r]
            arrays[f"vector_{r}"] = self.vectors[r]
        with p.open("wb") as fh:
            np.savez_compressed(fh, **arrays)  # type: ignore[arg-type]
        return p

    @classmethod
    def load(cls, path: str | Path) -> Trace:
        p = Path(path)
        check_regular_file(p, limit_bytes=TRACE_LIMIT, what="trace file")  # never a FIFO or device
        try:
            data = np.load(p, allow_pickle=False)
        except FileNotFoundError as err:
            raise UserError(f"{p}: no such trace file") from err
        except (OSError, ValueError, zipfile.BadZipFile) as err:
            # a zip without its directory: a recording cut short (the recorder killed)
            raise UserError(f"{p}: not a swarmctl trace (.npz): {err}") from err
        with data:
            try:
                version = int(data["format_version"]) if "format_version" in data.files else 1
                if version >= STREAMED_FORMAT_VERSION:
                    return cls._from_ticks(data, _read_ticks(data, p))
                return cls(
                    time_s=data["time_s"],
                    position=data["position"],
                    velocity=data["velocity"],
                    active=data["active"].astype(bool),
                    weights={r: data[f"weight_{r}"] for r in RULES},
                    vectors={r: data[f"vector_{r}"] for r in RULES},
                    target=data["target"],
                    obstacle_points=data["obstacle_points"],
                    vehicle_ids=tuple(str(s) for s in data["vehicle_ids"]),
                    units=str(data["units"]),
                )
            except KeyError as err:
                raise UserError(f"{p}: trace lacks array {err}") from err
            except (ValueError, zipfile.BadZipFile, EOFError) as err:
                raise UserError(f"{p}: inconsistent trace: {err}") from err

    @classmethod
    def _from_ticks(cls, data: np.lib.npyio.NpzFile, ticks: NDArray[np.void]) -> Trace:
        n = len(data["vehicle_ids"])
        shape = ticks.dtype["position"].shape
        if len(shape) != 2 or shape[0] != n:
            raise ValueError(f"{n} vehicle ids for records of positions {shape}")
        d = shape[1]
        return cls(
            time_s=ticks["time_s"],
            position=ticks["position"].reshape(-1, n, d),
            velocity=ticks["velocity"].reshape(-1, n, d),
            active=ticks["active"].reshape(-1, n),
            weights={r: ticks[f"weight_{r}"].reshape(-1, n) for r in RULES},
            vectors={r: ticks[f"vector_{r}"].reshape(-1, n, d) for r in RULES},
            target=ticks["target"].reshape(-1, d),
            obstacle_points=data["obstacle_points"],
            vehicle_ids=tuple(str(s) for s in data["vehicle_ids"]),
            units=str(data["units"]),
        )


def _read_ticks(data: np.lib.npyio.NpzFile, path: Path) -> NDArray[np.void]:
    """The ``ticks`` member of a streamed trace, read in pieces into one record array."""
    dtype = data["tick_dtype"].dtype
    count = int(data["tick_count"])
    archive = data.zip
    assert archive is not None  # an open NpzFile
    size = archive.getinfo("ticks").file_size
    if dtype.names is None or size != count * dtype.itemsize:
        raise ValueError(f"{size} bytes of ticks for {count} records of {dtype.itemsize} bytes")
    ticks = np.empty(count, dtype=dtype)
    out = ticks.view(np.uint8)
    at = 0
    with archive.open("ticks") as fh:
        while at < size:
            piece = fh.read(min(_READ_BYTES, size - at))
            if not piece:
                raise ValueError(f"{path}: the ticks end after {at} of {size} bytes")
            out[at: at + len(piece)] = np.frombuffer(piece, dtype=np.uint8)
            at += len(piece)
    return ticks
