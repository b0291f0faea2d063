"""The fleet's region frame: geodetic <-> east-north-up metres, and PX4 NED <-> region axes.

Pure functions (no I/O).  One region frame serves the whole fleet: its origin
is a :class:`~mission.vehicle.GeoPoint` (the mission's ``origin``, or the first
vehicle's home).  Each PX4 vehicle reports LOCAL_POSITION_NED relative to its
own local origin; :func:`local_origin_offset` ties that origin to the region
frame through HOME_POSITION (which carries both the geodetic home and the home
in local NED), so the precise local position is used in flight and the coarser
GLOBAL_POSITION_INT (1e-7 degree steps) only where nothing better is known.

Axes: PX4 local NED is north-east-down; the region frame is east-north-up:
``x_region = y_ned``, ``y_region = x_ned``, ``up = -z_ned``.  This module is the
one place that converts.
"""

from __future__ import annotations

import numpy as np

from mission.vehicle import GeoPoint

# WGS-84
_A = 6378137.0
_F = 1.0 / 298.257223563
_E2 = _F * (2.0 - _F)


def _ecef(lat: np.ndarray, lon: np.ndarray, alt: np.ndarray) -> np.ndarray:
    la, lo = np.radians(lat), np.radians(lon)
    n = _A / np.sqrt(1.0 - _E2 * np.sin(la) ** 2)
    return np.stack(
        [
            (n + alt) * np.cos(la) * np.cos(lo),
            (n + alt) * np.cos(la) * np.sin(lo),
            (n * (1.0 - _E2) + alt) * np.sin(la),
        ],
        axis=-1,
    )


def _rotation(origin: GeoPoint) -> np.ndarray:
    la, lo = np.radians(origin.lat), np.radians(origin.lon)
    return np.array(
        [
            [-np.sin(lo), np.cos(lo), 0.0],
            [-np.sin(la) * np.cos(lo), -np.sin(la) * np.sin(lo), np.cos(la)],
            [np.cos(la) * np.cos(lo), np.cos(la) * np.sin(lo), np.sin(la)],
        ]
    )


def geodetic_to_enu(lat: np.ndarray | float, lon: np.ndarray | float, alt: np.ndarray | float, origin: GeoPoint) -> np.ndarray:
    """East-north-up metres of geodetic points relative to ``origin`` (exact, via ECEF).

    Parameters
    ----------
    lat, lon : array_like
        Degrees.
    alt : array_like
        Metres above mean sea level (any consistent vertical datum).
    origin : GeoPoint
        The region frame's origin.

    Returns
    -------
    numpy.ndarray
        (..., 3) east, north, up in metres.
    """
    X = _ecef(np.asarray(lat, float), np.asarray(lon, float), np.asarray(alt, float))
    X0 = _ecef(np.asarray(origin.lat), np.asarray(origin.lon), np.asarray(origin.alt))
    return (X - X0) @ _rotation(origin).T


def enu_to_geodetic(enu: np.ndarray, origin: GeoPoint) -> np.ndarray:
    """Inverse of :func:`geodetic_to_enu`: (..., 3) -> (..., 3) lat, lon (deg), alt (m)."""
    X = np.asarray(enu, float) @ _rotation(origin) + _ecef(
        np.asarray(origin.lat), np.asarray(origin.lon), np.asarray(origin.alt)
    )
    x, y, z = X[..., 0], X[..., 1], X[..., 2]
    lon = np.arctan2(y, x)
    p = np.hypot(x, y)
    lat = np.arctan2(z, p * (1.0 - _E2))
    for _ in range(6):  # Bowring-style fixed point; converges to < 1e-12 rad in a few steps
        n = _A / np.sqrt(1.0 - _E2 * np.sin(lat) ** 2)
        alt = p / np.cos(lat) - n
        lat = np.arctan2(z, p * (1.0 - _E2 * n / (n + alt)))
    n = _A / np.sqrt(1.0 - _E2 * np.sin(lat) ** 2)
    alt = p / np.cos(lat) - n
    return np.stack([np.degrees(lat), np.degrees(lon), alt], axis=-1)


def ned_to_region(north: float, east: float, down: float) -> tuple[float, float, float]:
    """PX4 NED axes -> region axes (east, north, up)."""
    return east, north, -down


def region_to_ned(east: float, north: float, up: float = 0.0) -> tuple[float, float, float]:
    """Region axes (east, north, up) -> PX4 NED axes (north, east, down)."""
    return north, east, -up


def local_origin_offset(home: GeoPoint, home_local_ned: tuple[float, float, float], origin: GeoPoint) -> np.ndarray:
    """Region-frame (east, north, up) of a vehicle's local NED origin.

    Parameters
    ----------
    home : GeoPoint
        HOME_POSITION latitude/longitude/altitude.
    home_local_ned : tuple of float
        HOME_POSITION x, y, z: the same home in the vehicle's local NED frame.
    origin : GeoPoint
        The fleet's region-frame origin.

    Returns
    -------
    numpy.ndarray
        (3,) offset to add to a local position (converted to region axes).
    """
    e, n, u = geodetic_to_enu(home.lat, home.lon, home.alt, origin)
    he, hn, hu = ned_to_region(*home_local_ned)
    return np.array([e - he, n - hn, u - hu])
