"""Geodesy and the shared swarm frame.

Owns the conversion between WGS-84 geodetic coordinates and a local
north-east-down (NED) tangent frame about an origin, exact through ECEF so that
vehicles whose EKF origins differ by kilometres still share one frame to the
millimetre. Everything is vectorised over leading axes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "GeoPoint",
    "geodetic_from_ned",
    "ned_from_enu",
    "ned_from_geodetic",
]

# WGS-84 ellipsoid
_A_M = 6378137.0
_F = 1.0 / 298.257223563
_E2 = _F * (2.0 - _F)
_B_M = _A_M * (1.0 - _F)
_EP2 = (_A_M**2 - _B_M**2) / _B_M**2

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class GeoPoint:
    """A WGS-84 position: latitude and longitude in degrees, altitude in metres AMSL."""

    lat_deg: float
    lon_deg: float
    alt_m: float = 0.0

    def __post_init__(self) -> None:
        for name in ("lat_deg", "lon_deg", "alt_m"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"{name} must be finite")
        if not -90.0 <= self.lat_deg <= 90.0:
            raise ValueError(f"lat_deg {self.lat_deg} outside [-90, 90]")
        if not -180.0 <= self.lon_deg <= 180.0:
            raise ValueError(f"lon_deg {self.lon_deg} outside [-180, 180]")


def _ecef(lat_deg: FloatArray, lon_deg: FloatArray, alt_m: FloatArray) -> FloatArray:
    lat = np.radians(lat_deg)
    lon = np.radians(lon_deg)
    sin_lat = np.sin(lat)
    n = _A_M / np.sqrt(1.0 - _E2 * sin_lat**2)
    x = (n + alt_m) * np.cos(lat) * np.cos(lon)
    y = (n + alt_m) * np.cos(lat) * np.sin(lon)
    z = (n * (1.0 - _E2) + alt_m) * sin_lat
    return np.stack([x, y, z], axis=-1)


def _rotation_ecef_to_ned(origin: GeoPoint) -> FloatArray:
    lat = math.radians(origin.lat_deg)
    lon = math.radians(origin.lon_deg)
    sl, cl = math.sin(lat), math.cos(lat)
    so, co = math.sin(lon), math.cos(lon)
    return np.array(
        [
            [-sl * co, -sl * so, cl],
            [-so, co, 0.0],
            [-cl * co, -cl * so, -sl],
        ]
    )


def ned_from_geodetic(
    lat_deg: ArrayLike, lon_deg: ArrayLike, alt_m: ArrayLike, origin: GeoPoint
) -> FloatArray:
    """Local NED metres (..., 3) of geodetic points about ``origin`` (alt AMSL, down positive)."""
    lat = np.asarray(lat_deg, dtype=np.float64)
    lon = np.asarray(lon_deg, dtype=np.float64)
    alt = np.asarray(alt_m, dtype=np.float64)
    lat, lon, alt = np.broadcast_arrays(lat, lon, alt)
    p = _ecef(lat, lon, alt)
    p0 = _ecef(
        np.array(origin.lat_deg), np.array(origin.lon_deg), np.array(origin.alt_m)
    )
    rot = _rotation_ecef_to_ned(origin)
    result: FloatArray = (p - p0) @ rot.T
    return result


def geodetic_from_ned(
    ned_m: ArrayLike, origin: GeoPoint
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Geodetic (lat_deg, lon_deg, alt_m AMSL) arrays of local NED points (..., 3) about ``origin``."""
    ned = np.asarray(ned_m, dtype=np.float64)
    if ned.shape[-1] != 3:
        raise ValueError(f"ned_m must have a last axis of 3, got shape {ned.shape}")
    rot = _rotation_ecef_to_ned(origin)
    p0 = _ecef(
        np.array(origin.lat_deg), np.array(origin.lon_deg), np.array(origin.alt_m)
    )
    x, y, z = np.moveaxis(ned @ rot + p0, -1, 0)
    # Bowring's closed form: sub-millimetre for any altitude a drone reaches.
    lon = np.arctan2(y, x)
    p = np.hypot(x, y)
    theta = np.arctan2(z * _A_M, p * _B_M)
    lat = np.arctan2(
        z + _EP2 * _B_M * np.sin(theta) ** 3, p - _E2 * _A_M * np.cos(theta) ** 3
    )
    n = _A_M / np.sqrt(1.0 - _E2 * np.sin(lat) ** 2)
    alt = p / np.cos(lat) - n
    return np.degrees(lat), np.degrees(lon), alt


def ned_from_enu(enu: ArrayLike) -> FloatArray:
    """Swap an ENU vector (..., 3) to NED (north, east, down)."""
    v = np.asarray(enu, dtype=np.float64)
    return np.stack([v[..., 1], v[..., 0], -v[..., 2]], axis=-1)
