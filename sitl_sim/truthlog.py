"""Ground truth and crash events as JSON lines, for runs where the SITL is a subprocess.

Owns the log format (one JSON object per line):
``{"t": 12.3, "event": "crash", "system_id": 4, "cause": "obstacle", "position_ned_m": [...]}``
and, every ``1 / rate_hz`` sim seconds,
``{"t": 12.0, "truth": [{"system_id": 1, "position_ned_m": [...], "velocity_ned_m_s": [...],
"armed": true, "mode": "OFFBOARD", "crashed": false}, ...]}``. Positions are world NED metres.
"""

from __future__ import annotations

import asyncio
import json
from dataclasses import asdict
from pathlib import Path
from typing import IO

from sitl_sim.simulator import CrashEvent, Simulator

__all__ = ["TruthLog"]


class TruthLog:
    def __init__(self, sim: Simulator, path: Path, rate_hz: float = 1.0) -> None:
        self.sim = sim
        self.path = path
        self.rate_hz = rate_hz
        self._file: IO[str] | None = None

    def __enter__(self) -> TruthLog:
        self._file = self.path.open("w", encoding="utf-8")
        self.sim.crash_listeners.append(self.crash)
        return self

    def __exit__(self, *exc: object) -> None:
        self.sim.crash_listeners.remove(self.crash)
        if self._file is not None:
            self.snapshot()
            self._file.close()
            self._file = None

    def _write(self, record: dict[str, object]) -> None:
        if self._file is not None:
            self._file.write(json.dumps(record) + "\n")
            self._file.flush()

    def crash(self, event: CrashEvent) -> None:
        self._write({"t": round(event.time_s, 3), "event": "crash", **asdict(event)})

    def snapshot(self) -> None:
        truth = []
        for sid in self.sim.config.system_ids:
            t = self.sim.truth(sid)
            truth.append({
                "system_id": sid,
                "position_ned_m": [round(x, 3) for x in t.position_ned_m],
                "velocity_ned_m_s": [round(x, 3) for x in t.velocity_ned_m_s],
                "armed": t.armed, "mode": t.mode, "crashed": t.crashed,
            })  # fmt: skip
        self._write({"t": round(self.sim.time_s, 3), "truth": truth})

    async def run(self) -> None:
        """Snapshot every 1/rate_hz sim seconds until cancelled."""
        period_wall_s = 1.0 / (self.rate_hz * self.sim.config.speedup)
        while True:
            self.snapshot()
            await asyncio.sleep(period_wall_s)
