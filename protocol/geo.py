"""Local tangent plane about an origin: ENU / NED metres <-> WGS-84 latitude, longitude, altitude.

The horizontal coordinates are the exact tangent-plane (ENU) projection of the point
*at the origin's altitude* (``(lat, lon, alt0)`` through ECEF, rotated into the origin's
east/north axes); the vertical coordinate is the altitude difference ``alt − alt0``. So
horizontal and vertical are separable, as in the paper's model (x, y in the horizontal
plane, z = height), and the mapping is exactly invertible (the inverse is a short
fixed-point iteration that converges to well below a micrometre).

Accuracy: the tangent plane is an orthographic projection, so a distance d from the
origin (measured at the origin's altitude) appears as ``R·sin(d/R)``: 4 mm short at
10 km, 0.5 mm at 5 km; the tests check it against Vincenty's geodesic to < 1 cm over
10 km. Directions from the origin are exact, altitudes are exact, and round trips are
exact to ~1e-8 m. (Distances at the origin's altitude h are (1 + h/R) times those on
the ellipsoid: 0.5 m per 7 km at h = 488 m. That is geometry, not error.)

Every array argument may have any leading shape; the last axis of an ENU/NED array is
``(3,)``. Angles are degrees at the API, altitudes metres above the WGS-84 ellipsoid
(the simulator treats them as AMSL: there is no geoid).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "WGS84_A",
    "WGS84_E2",
    "LocalFrame",
    "ecef_to_geodetic",
    "enu_to_ned",
    "geodetic_to_ecef",
    "ned_to_enu",
]

WGS84_A = 6378137.0
"""WGS-84 semi-major axis, m."""
WGS84_F = 1.0 / 298.257223563
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)
"""WGS-84 first eccentricity squared."""
_B = WGS84_A * (1.0 - WGS84_F)
_EP2 = WGS84_E2 / (1.0 - WGS84_E2)


def enu_to_ned(a: np.ndarray) -> np.ndarray:
    """(…, 3) ENU → NED: ``(n, e, d) = (y, x, −z)``. Works for positions and velocities."""
    a = np.asarray(a, dtype=float)
    return np.stack([a[..., 1], a[..., 0], -a[..., 2]], axis=-1)


def ned_to_enu(a: np.ndarray) -> np.ndarray:
    """(…, 3) NED → ENU: ``(x, y, z) = (e, n, −d)``. Its own inverse's inverse."""
    a = np.asarray(a, dtype=float)
    return np.stack([a[..., 1], a[..., 0], -a[..., 2]], axis=-1)


def geodetic_to_ecef(lat_deg, lon_deg, alt_m) -> np.ndarray:
    """WGS-84 geodetic → ECEF, metres; returns (…, 3)."""
    lat = np.radians(np.asarray(lat_deg, dtype=float))
    lon = np.radians(np.asarray(lon_deg, dtype=float))
    h = np.asarray(alt_m, dtype=float)
    s = np.sin(lat)
    c = np.cos(lat)
    n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * s * s)
    return np.stack(
        [(n + h) * c * np.cos(lon), (n + h) * c * np.sin(lon), (n * (1.0 - WGS84_E2) + h) * s],
        axis=-1,
    )


def ecef_to_geodetic(xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ECEF (…, 3) → WGS-84 (lat°, lon°, alt m) by Bowring's formula.

    Accurate to a few micrometres for points within tens of kilometres of the
    ellipsoid surface (the only ones this project meets); checked in the tests.
    """
    xyz = np.asarray(xyz, dtype=float)
    x, y, z = xyz[..., 0], xyz[..., 1], xyz[..., 2]
    lon = np.arctan2(y, x)
    p = np.hypot(x, y)
    th = np.arctan2(z * WGS84_A, p * _B)
    st, ct = np.sin(th), np.cos(th)
    lat = np.arctan2(z + _EP2 * _B * st**3, p - WGS84_E2 * WGS84_A * ct**3)
    s = np.sin(lat)
    n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * s * s)
    h = p * np.cos(lat) + z * s - WGS84_A * WGS84_A / n
    return np.degrees(lat), np.degrees(lon), h


@dataclass(frozen=True)
class LocalFrame:
    """A local ENU frame about ``(lat0°, lon0°, alt0 m)``; NED helpers alongside.

    ``to_enu`` / ``to_geodetic`` are vectorised and inverse to each other. NED here is
    the same frame with axes (north, east, down).
    """

    lat0: float
    lon0: float
    alt0: float
    iterations: int = field(default=1, compare=False)
    """Height corrections in :meth:`to_geodetic`; one gives < 1 µm within 50 km."""
    _x0: np.ndarray = field(init=False, repr=False, compare=False)
    _rot: np.ndarray = field(init=False, repr=False, compare=False)
    _r: float = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not (-90.0 < self.lat0 < 90.0 and -180.0 <= self.lon0 <= 180.0):
            raise ValueError(f"origin out of range: lat {self.lat0}, lon {self.lon0}")
        lat, lon = np.radians(self.lat0), np.radians(self.lon0)
        sl, cl, so, co = np.sin(lat), np.cos(lat), np.sin(lon), np.cos(lon)
        rot = np.array(
            [
                [-so, co, 0.0],  # east
                [-sl * co, -sl * so, cl],  # north
                [cl * co, cl * so, sl],  # up
            ]
        )
        rot.setflags(write=False)
        x0 = geodetic_to_ecef(self.lat0, self.lon0, self.alt0)
        x0.setflags(write=False)
        object.__setattr__(self, "_x0", x0)
        object.__setattr__(self, "_rot", rot)
        n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * sl * sl)
        object.__setattr__(self, "_r", float(n + self.alt0))

    def to_enu(self, lat_deg, lon_deg, alt_m) -> np.ndarray:
        """Geodetic → (…, 3) ENU metres.

        East/north are the tangent-plane projection of ``(lat, lon, alt0)``; up is ``alt − alt0``.
        """
        p = geodetic_to_ecef(lat_deg, lon_deg, np.full(np.shape(lat_deg), self.alt0))
        d = p - self._x0
        e = d @ self._rot[0]
        n = d @ self._rot[1]
        return np.stack([e, n, np.asarray(alt_m, dtype=float) - self.alt0], axis=-1)

    def to_geodetic(self, enu: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(…, 3) ENU metres → (lat°, lon°, alt m); the exact inverse of :meth:`to_enu`."""
        enu = np.asarray(enu, dtype=float)
        e, n = enu[..., 0], enu[..., 1]
        # The point on the plane's normal through (e, n) whose height is alt0: start from
        # the sphere's drop below the plane and correct by the height error (slope ≈ 1).
        u = -(e * e + n * n) / (2.0 * self._r)
        base = self._x0 + e[..., None] * self._rot[0] + n[..., None] * self._rot[1]
        for _ in range(self.iterations):
            _, _, h = ecef_to_geodetic(base + u[..., None] * self._rot[2])
            u = u - (h - self.alt0)
        lat, lon, _ = ecef_to_geodetic(base + u[..., None] * self._rot[2])
        return lat, lon, enu[..., 2] + self.alt0

    def to_ned(self, lat_deg, lon_deg, alt_m) -> np.ndarray:
        """Geodetic → (…, 3) NED metres about the origin."""
        return enu_to_ned(self.to_enu(lat_deg, lon_deg, alt_m))

    def ned_to_geodetic(self, ned: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(…, 3) NED metres → (lat°, lon°, alt m)."""
        return self.to_geodetic(ned_to_enu(ned))

    def shifted(self, enu: np.ndarray | tuple[float, float, float]) -> LocalFrame:
        """The frame whose origin is the point ``enu`` of this frame."""
        lat, lon, alt = self.to_geodetic(np.asarray(enu, dtype=float))
        return LocalFrame(float(lat), float(lon), float(alt))
