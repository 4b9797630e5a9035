"""Each vehicle's EKF origin and the exact map between its local frame and the world frame.

Owns the per-vehicle frame bookkeeping. Both frames are WGS-84 tangent planes
(``swarmctl.frames``), i.e. rigid transforms of ECEF, so the map between them is
exactly affine: ``local = R @ world + t``. R and t are measured once through
``swarmctl.frames`` at start-up, after which converting 250 vehicles' positions
is one einsum instead of 250 geodesy calls per telemetry tick.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from swarmctl.frames import GeoPoint, geodetic_from_ned, ned_from_geodetic

__all__ = ["Origins"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Origins:
    home: GeoPoint  # world origin
    origins: tuple[GeoPoint, ...]  # each vehicle's EKF origin
    rotation: FloatArray  # (N, 3, 3) world -> local
    translation: FloatArray  # (N, 3)

    @classmethod
    def build(cls, home: GeoPoint, offsets_ned_m: FloatArray) -> Origins:
        offsets = np.asarray(offsets_ned_m, dtype=np.float64).reshape(-1, 3)
        lat, lon, alt = geodetic_from_ned(offsets, home)
        origins = tuple(GeoPoint(float(a), float(o), float(h)) for a, o, h in zip(lat, lon, alt, strict=True))
        probe = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
        plat, plon, palt = geodetic_from_ned(probe, home)
        rot = np.zeros((len(origins), 3, 3))
        trans = np.zeros((len(origins), 3))
        for i, origin in enumerate(origins):
            local = ned_from_geodetic(plat, plon, palt, origin)
            trans[i] = local[0]
            rot[i] = (local[1:] - local[0]).T
        return cls(home, origins, rot, trans)

    def local_from_world(self, world_ned_m: FloatArray) -> FloatArray:
        out: FloatArray = np.einsum("nij,nj->ni", self.rotation, world_ned_m) + self.translation
        return out

    def local_velocity(self, world_velocity: FloatArray) -> FloatArray:
        out: FloatArray = np.einsum("nij,nj->ni", self.rotation, world_velocity)
        return out

    def world_from_local(self, i: int, local_ned_m: FloatArray) -> FloatArray:
        out: FloatArray = self.rotation[i].T @ (np.asarray(local_ned_m) - self.translation[i])
        return out

    def world_velocity_from_local(self, i: int, local_velocity: FloatArray) -> FloatArray:
        out: FloatArray = self.rotation[i].T @ np.asarray(local_velocity)
        return out

    def world_from_geodetic(self, lat_deg: float, lon_deg: float, alt_m: float) -> FloatArray:
        return ned_from_geodetic(lat_deg, lon_deg, alt_m, self.home)

    def geodetic(self, world_ned_m: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        return geodetic_from_ned(world_ned_m, self.home)
