"""Where a run stands on the globe: :class:`Placement` takes the run's coordinates (its CRS) to the local
east-north-up frame of the site's centre, in which the viewer's tiles are written, and back from longitude
and latitude (the imagery overlays). Heights are shifted by the site's ground height, so that the ground
stands on the ellipsoid the viewer draws (it loads no terrain).

A run without a CRS, or in a local frame (the synthetic town), has no place: it is put at
:data:`DEFAULT_ORIGIN`, its x east and y north, and the page says so."""

from __future__ import annotations

import dataclasses

import numpy as np
from pyproj import CRS, Transformer

DEFAULT_ORIGIN = (8.5476, 47.3763)       # lon, lat (deg): where a run without a CRS is shown (Zurich)
_GEODETIC = CRS.from_epsg(4979)          # WGS 84 lon, lat, ellipsoidal height
_ECEF = CRS.from_epsg(4978)


def enu_basis(lon_deg: float, lat_deg: float) -> np.ndarray:
    """Rows: the east, north and up unit vectors (ECEF) at (lon, lat)."""
    lo, la = np.radians(lon_deg), np.radians(lat_deg)
    return np.array([[-np.sin(lo), np.cos(lo), 0.0],
                     [-np.sin(la) * np.cos(lo), -np.sin(la) * np.sin(lo), np.cos(la)],
                     [np.cos(la) * np.cos(lo), np.cos(la) * np.sin(lo), np.sin(la)]])


@dataclasses.dataclass
class Placement:
    """``crs``: the run's CRS (None or a local frame: placed at ``origin``); ``centre``: the site's centre in
    it (x, y); ``z0``: its ground height, subtracted from every height."""

    crs: object
    centre: tuple[float, float]
    z0: float
    origin: tuple[float, float] = DEFAULT_ORIGIN

    def __post_init__(self):
        self.georeferenced = self.crs is not None and (self.crs.is_projected or self.crs.is_geographic)
        if self.georeferenced:
            self._to_geo = Transformer.from_crs(self.crs, "EPSG:4326", always_xy=True)
            self._from_geo = Transformer.from_crs("EPSG:4326", self.crs, always_xy=True)
            self.origin = tuple(float(v) for v in self._to_geo.transform(*self.centre))
        self._geo_to_ecef = Transformer.from_crs(_GEODETIC, _ECEF, always_xy=True)
        self._ecef_to_geo = Transformer.from_crs(_ECEF, _GEODETIC, always_xy=True)
        self.basis = enu_basis(*self.origin)
        self.origin_ecef = np.array(self._geo_to_ecef.transform(self.origin[0], self.origin[1], 0.0))

    def note(self) -> str:
        if self.georeferenced:
            return (f"placed by its CRS ({self.crs.name}); the site's centre is at {self.origin[0]:.6f} E, "
                    f"{self.origin[1]:.6f} N, its heights shifted by {-self.z0:+.2f} m onto the ellipsoid")
        return (f"the run has no geographic CRS ({self.crs.name if self.crs is not None else 'none'}): it is shown "
                f"at the default place {self.origin[0]:.4f} E, {self.origin[1]:.4f} N (x east, y north), not "
                f"where it is; heights shifted by {-self.z0:+.2f} m")

    def to_enu(self, xyz: np.ndarray) -> np.ndarray:
        """Run coordinates [N, 3] -> metres east, north, up of the origin (ground at up = 0)."""
        xyz = np.asarray(xyz, dtype=np.float64)
        if not self.georeferenced:
            return np.column_stack([xyz[:, 0] - self.centre[0], xyz[:, 1] - self.centre[1], xyz[:, 2] - self.z0])
        lon, lat = self._to_geo.transform(xyz[:, 0], xyz[:, 1])
        ecef = np.column_stack(self._geo_to_ecef.transform(lon, lat, xyz[:, 2] - self.z0))
        return (ecef - self.origin_ecef) @ self.basis.T

    def lonlat(self, xy: np.ndarray) -> np.ndarray:
        """Run coordinates [N, 2] -> lon, lat (deg) on the ellipsoid."""
        xy = np.asarray(xy, dtype=np.float64)
        if self.georeferenced:
            return np.column_stack(self._to_geo.transform(xy[:, 0], xy[:, 1]))
        enu = np.column_stack([xy[:, 0] - self.centre[0], xy[:, 1] - self.centre[1], np.zeros(len(xy))])
        ecef = self.origin_ecef + enu @ self.basis
        lon, lat, _ = self._ecef_to_geo.transform(ecef[:, 0], ecef[:, 1], ecef[:, 2])
        return np.column_stack([lon, lat])

    def from_lonlat(self, lonlat: np.ndarray) -> np.ndarray:
        """lon, lat (deg) [N, 2] -> run coordinates x, y."""
        ll = np.asarray(lonlat, dtype=np.float64)
        if self.georeferenced:
            return np.column_stack(self._from_geo.transform(ll[:, 0], ll[:, 1]))
        ecef = np.column_stack(self._geo_to_ecef.transform(ll[:, 0], ll[:, 1], np.zeros(len(ll))))
        enu = (ecef - self.origin_ecef) @ self.basis.T
        return np.column_stack([enu[:, 0] + self.centre[0], enu[:, 1] + self.centre[1]])

    def transform(self) -> list[float]:
        """The 4x4 east-north-up -> ECEF matrix of the origin, column-major (a tileset's ``transform``)."""
        m = np.eye(4)
        m[:3, :3] = self.basis.T
        m[:3, 3] = self.origin_ecef
        return [float(v) for v in m.T.ravel()]
