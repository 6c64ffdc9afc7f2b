"""Point clouds on disk: PLY (plyfile, CRS in a ``.prj`` sidecar) and LAS/LAZ (laspy, CRS in the WKT
or GeoTIFF-key VLRs).

In memory a cloud is a :class:`PointCloud`: float64 ``xyz`` [N, 3] plus named per-point
attributes (``rgb`` uint8 [N, 3], ``normals`` float32 [N, 3], ``classification`` uint8
[N], and any scalar field), its CRS, and, for a cloud read from LAS/LAZ, the file's own point
records and header (``las``). A cloud written from one read from LAS is those records, with their
VLRs, EVLRs and every dimension (extra bytes included), changed only where the stage changed them:
the classification, or the coordinates of a moved cloud.
"""

from __future__ import annotations

import dataclasses
import logging
import pathlib

import numpy as np

from gsrecon.core.crs import parse_crs, read_sidecar, same_crs, write_sidecar
from gsrecon.core.errors import InputDataError, check_shape
from gsrecon.core.io.atomic import atomic_path, require_file

log = logging.getLogger(__name__)


@dataclasses.dataclass
class LasRecords:
    """The point records and header of a LAS/LAZ file, kept so that a derived cloud writes them back."""

    header: object   # laspy.LasHeader (VLRs inside)
    points: object   # laspy.ScaleAwarePointRecord
    evlrs: object    # laspy.VLRList or None

    def subset(self, index) -> "LasRecords":
        return LasRecords(self.header, self.points[index], self.evlrs)


@dataclasses.dataclass
class PointCloud:
    xyz: np.ndarray  # [N, 3] float64, metres
    fields: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)  # each [N] or [N, k]
    crs: object = None                 # pyproj CRS; None where the source named none
    las: LasRecords | None = None      # the LAS/LAZ records this cloud was read from

    def __post_init__(self):
        self.xyz = np.asarray(self.xyz, dtype=np.float64)
        check_shape("xyz", self.xyz, (None, 3))
        for k, v in self.fields.items():
            if len(v) != len(self.xyz):
                raise InputDataError(f"point field {k!r} has {len(v)} values for {len(self.xyz)} points")

    def __len__(self) -> int:
        return len(self.xyz)

    def subset(self, mask_or_index) -> "PointCloud":
        return PointCloud(self.xyz[mask_or_index], {k: v[mask_or_index] for k, v in self.fields.items()}, self.crs,
                          self.las.subset(mask_or_index) if self.las is not None else None)


_VEC = {"rgb": ("red", "green", "blue"), "normals": ("nx", "ny", "nz")}


def _ply_dtype(key: str, value: np.ndarray) -> np.ndarray:
    """PLY has no 64-bit integers or booleans: narrow them (loudly if values do not fit)."""
    if value.dtype == np.bool_:
        return value.astype(np.uint8)
    if value.dtype.kind in "iu" and value.dtype.itemsize == 8:
        target = np.int32 if value.dtype.kind == "i" else np.uint32
        info = np.iinfo(target)
        if value.size and (value.min() < info.min or value.max() > info.max):
            raise InputDataError(f"point field {key!r} does not fit in 32 bits, which PLY needs")
        return value.astype(target)
    return value


def write_ply(path, cloud: PointCloud) -> None:
    """Binary little-endian PLY with float64 x, y, z and every field of ``cloud``."""
    from plyfile import PlyData, PlyElement

    cols = [("x", "f8"), ("y", "f8"), ("z", "f8")]
    arrays = [cloud.xyz[:, 0], cloud.xyz[:, 1], cloud.xyz[:, 2]]
    for key, value in cloud.fields.items():
        value = _ply_dtype(key, np.asarray(value))
        if key in _VEC:
            for i, name in enumerate(_VEC[key]):
                cols.append((name, value.dtype.str))
                arrays.append(value[:, i])
        elif value.ndim == 1:
            cols.append((key, value.dtype.str))
            arrays.append(value)
        else:
            for i in range(value.shape[1]):
                cols.append((f"{key}_{i}", value.dtype.str))
                arrays.append(value[:, i])
    data = np.empty(len(cloud), dtype=cols)
    for (name, _), arr in zip(cols, arrays):
        data[name] = arr
    with atomic_path(path) as tmp:
        PlyData([PlyElement.describe(data, "vertex")], byte_order="<").write(str(tmp))
    write_sidecar(path, cloud.crs)


def read_ply(path) -> PointCloud:
    from plyfile import PlyData

    path = require_file(path)
    try:
        ply = PlyData.read(str(path))
        v = ply["vertex"].data
    except Exception as e:  # plyfile raises several types for malformed files
        raise InputDataError(f"{path}: not a readable PLY point cloud ({e})") from None
    names = v.dtype.names
    if not {"x", "y", "z"} <= set(names):
        raise InputDataError(f"{path}: PLY vertex element lacks x, y, z")
    xyz = np.stack([v["x"], v["y"], v["z"]], axis=1).astype(np.float64)
    fields: dict[str, np.ndarray] = {}
    used = {"x", "y", "z"}
    for key, comps in _VEC.items():
        if set(comps) <= set(names):
            fields[key] = np.stack([v[c] for c in comps], axis=1)
            used |= set(comps)
    for n in names:
        if n not in used:
            fields[n] = np.asarray(v[n])
    return PointCloud(xyz, fields, read_sidecar(path))


def write_las(path, cloud: PointCloud, scale: float = 0.001) -> None:
    """LAS/LAZ by suffix. A cloud read from LAS writes its own records back (:class:`LasRecords`); any other
    is LAS 1.4 point format 7 (xyz, returns, classification, RGB, GPS time) with its CRS as a WKT VLR."""
    import laspy

    if cloud.las is not None:
        las = _derived_las(cloud)
    else:
        header = laspy.LasHeader(point_format=7, version="1.4")
        mins = cloud.xyz.min(axis=0) if len(cloud) else np.zeros(3)
        header.offsets = np.floor(mins)
        header.scales = np.array([scale, scale, scale])
        if cloud.crs is not None:
            header.add_crs(cloud.crs)
        las = laspy.LasData(header)
        las.x, las.y, las.z = cloud.xyz[:, 0], cloud.xyz[:, 1], cloud.xyz[:, 2]
        f = cloud.fields
        if "classification" in f:
            las.classification = np.asarray(f["classification"], dtype=np.uint8)
        if "rgb" in f:
            rgb = np.asarray(f["rgb"], dtype=np.uint16) * 257  # LAS colour is 16 bit
            las.red, las.green, las.blue = rgb[:, 0], rgb[:, 1], rgb[:, 2]
        for key in ("intensity", "return_number", "number_of_returns", "gps_time"):
            if key in f:
                setattr(las, key, f[key])
    with atomic_path(path) as tmp:
        las.write(str(tmp))


def _derived_las(cloud: PointCloud):
    """The source records with this cloud's classification (and its coordinates, where it was moved)."""
    import copy

    import laspy

    rec = cloud.las
    las = laspy.LasData(copy.deepcopy(rec.header), points=rec.points.copy())
    if rec.evlrs:
        las.evlrs = copy.deepcopy(rec.evlrs)
    if "classification" in cloud.fields:
        cls = np.asarray(cloud.fields["classification"])
        if las.header.point_format.id < 6 and cls.size and cls.max() > 31:
            raise InputDataError(f"class {int(cls.max())} does not fit LAS point format {las.header.point_format.id} "
                                 f"(classes 0-31)")
        las.classification = cls.astype(np.uint8)
    if cloud.crs is not None and not same_crs(las_crs(las.header, "the source records"), cloud.crs):
        las.header.add_crs(cloud.crs)        # reprojected or assigned: the CRS records say so
    old = np.stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)], axis=1)
    tol = np.asarray(las.header.scales) / 2 + 1e-9
    if len(cloud) and (np.abs(old - cloud.xyz) > tol).any():
        las.header.offsets = np.floor(cloud.xyz.min(axis=0))
        las.x, las.y, las.z = cloud.xyz[:, 0], cloud.xyz[:, 1], cloud.xyz[:, 2]
    return las


def las_crs(header, path):
    """The CRS of a LAS header's VLRs (WKT or GeoTIFF keys), or None; a malformed one warns."""
    try:
        crs = header.parse_crs()
    except Exception as e:   # laspy/pyproj raise several types for odd VLRs
        log.warning("%s: the CRS records cannot be read (%s); treating the cloud as having no CRS", path, e)
        return None
    return parse_crs(crs, str(path)) if crs is not None else None


def read_las(path) -> PointCloud:
    """Every point with its records kept (:class:`LasRecords`) and the CRS of its VLRs."""
    import laspy
    from laspy.errors import LaspyException, PointFormatNotSupported

    path = require_file(path)
    try:
        las = laspy.read(str(path))
    except PointFormatNotSupported as e:
        raise InputDataError(f"{path}: LAS point format {e.args[0] if e.args else '?'} is unknown (LAS 1.4 defines "
                             f"formats 0-10); the file is damaged or not LAS") from None
    except (LaspyException, OSError, ValueError, EOFError) as e:
        raise InputDataError(f"{path}: not a readable LAS/LAZ file ({e})") from None
    xyz = np.stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)], axis=1)
    fields = {"classification": np.asarray(las.classification, dtype=np.uint8)}
    dims = set(las.point_format.dimension_names)
    if {"red", "green", "blue"} <= dims:
        rgb = np.stack([las.red, las.green, las.blue], axis=1)
        fields["rgb"] = (rgb // 257 if rgb.max(initial=0) > 255 else rgb).astype(np.uint8)
    for key in ("intensity", "return_number", "number_of_returns"):
        if key in dims:
            fields[key] = np.asarray(las[key])
    crs = las_crs(las.header, path)
    if crs is None:
        log.warning("%s: no CRS in the LAS header; outputs from it will have none (give --crs to assign one)", path)
    return PointCloud(xyz, fields, crs, LasRecords(las.header, las.points, las.evlrs))


def read_cloud(path) -> PointCloud:
    suffix = pathlib.Path(path).suffix.lower()
    if suffix == ".ply":
        return read_ply(path)
    if suffix in (".las", ".laz"):
        return read_las(path)
    raise InputDataError(f"{path}: unknown point cloud format {suffix!r}; use .ply, .las or .laz")


def write_cloud(path, cloud: PointCloud) -> None:
    suffix = pathlib.Path(path).suffix.lower()
    if suffix == ".ply":
        return write_ply(path, cloud)
    if suffix in (".las", ".laz"):
        return write_las(path, cloud)
    raise InputDataError(f"{path}: unknown point cloud format {suffix!r}; use .ply, .las or .laz")
