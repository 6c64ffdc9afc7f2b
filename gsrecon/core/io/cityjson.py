"""CityJSON 2.0: writing building solids, reading them back, and validating files.

Validation has two layers:

* :data:`CITYJSON_SCHEMA`, a JSON Schema for the core of CityJSON 2.0 (root object,
  transform, CityObjects, geometry nesting by type, semantic surfaces) written from the
  specification (https://www.cityjson.org/specs/2.0.1/). The official schema files are
  not packaged on PyPI and ``cjvalpy`` has no wheel for our Python; when one becomes
  installable it should replace this (see ``docs/architecture.md``).
* :func:`validate_cityjson` adds what a schema cannot say: vertex indices in range,
  semantic ``values`` shaped like ``boundaries``, and (for Solids) closed, watertight,
  consistently oriented shells with positive volume, checked with trimesh.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from gsrecon.core.errors import InputDataError
from gsrecon.core.io.atomic import read_json, write_json

CITY_OBJECT_TYPES = [
    "Bridge", "BridgePart", "BridgeInstallation", "BridgeConstructiveElement", "BridgeRoom",
    "BridgeFurniture", "Building", "BuildingPart", "BuildingInstallation",
    "BuildingConstructiveElement", "BuildingFurniture", "BuildingStorey", "BuildingRoom",
    "BuildingUnit", "CityFurniture", "CityObjectGroup", "LandUse", "OtherConstruction",
    "PlantCover", "SolitaryVegetationObject", "TINRelief", "TransportSquare", "Railway",
    "Road", "Tunnel", "TunnelPart", "TunnelInstallation", "TunnelConstructiveElement",
    "TunnelHollowSpace", "TunnelFurniture", "WaterBody", "Waterway", "GenericCityObject",
]
SEMANTIC_TYPES = [
    "RoofSurface", "GroundSurface", "WallSurface", "ClosureSurface", "OuterCeilingSurface",
    "OuterFloorSurface", "Window", "Door", "InteriorWallSurface", "CeilingSurface", "FloorSurface",
    "WaterSurface", "WaterGroundSurface", "WaterClosureSurface", "TrafficArea", "AuxiliaryTrafficArea",
    "TransportationMarking", "TransportationHole",
]


def _nested(depth: int) -> dict:
    node: dict = {"type": "integer", "minimum": 0}
    for _ in range(depth):
        node = {"type": "array", "items": node}
    return node


_SEMANTICS = {
    "type": "object",
    "required": ["surfaces", "values"],
    "properties": {
        "surfaces": {"type": "array", "items": {
            "type": "object", "required": ["type"],
            "properties": {"type": {"anyOf": [{"enum": SEMANTIC_TYPES}, {"type": "string", "pattern": "^\\+"}]},
                           "parent": {"type": "integer"}, "children": {"type": "array"}}}},
        "values": {"type": ["array", "null"]},
    },
}


def _geometry(kind: str, depth: int) -> dict:
    return {
        "type": "object",
        "required": ["type", "lod", "boundaries"],
        "properties": {
            "type": {"const": kind},
            "lod": {"type": "string", "pattern": "^[0-3](\\.[0-3])?$"},
            "boundaries": _nested(depth),
            "semantics": _SEMANTICS,
            "material": {"type": "object"},
            "texture": {"type": "object"},
        },
        "additionalProperties": False,
    }


CITYJSON_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "CityJSON 2.0 core (gsrecon)",
    "type": "object",
    "required": ["type", "version", "transform", "CityObjects", "vertices"],
    "properties": {
        "type": {"const": "CityJSON"},
        "version": {"const": "2.0"},
        "transform": {
            "type": "object", "required": ["scale", "translate"],
            "properties": {
                "scale": {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3},
                "translate": {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3},
            },
            "additionalProperties": False,
        },
        "metadata": {"type": "object"},
        "extensions": {"type": "object"},
        "appearance": {"type": "object"},
        "geometry-templates": {"type": "object"},
        "vertices": {"type": "array", "items": {"type": "array", "items": {"type": "integer"},
                                                  "minItems": 3, "maxItems": 3}},
        "CityObjects": {
            "type": "object",
            "additionalProperties": {
                "type": "object",
                "required": ["type"],
                "properties": {
                    "type": {"anyOf": [{"enum": CITY_OBJECT_TYPES}, {"type": "string", "pattern": "^\\+"}]},
                    "attributes": {"type": "object"},
                    "geographicalExtent": {"type": "array", "items": {"type": "number"},
                                           "minItems": 6, "maxItems": 6},
                    "children": {"type": "array", "items": {"type": "string"}},
                    "parents": {"type": "array", "items": {"type": "string"}},
                    "geometry": {"type": "array", "items": {"oneOf": [
                        _geometry("MultiPoint", 1), _geometry("MultiLineString", 2),
                        _geometry("MultiSurface", 3), _geometry("CompositeSurface", 3),
                        _geometry("Solid", 4), _geometry("MultiSolid", 5), _geometry("CompositeSolid", 5),
                        {"type": "object", "properties": {"type": {"const": "GeometryInstance"}},
                         "required": ["type", "template", "boundaries", "transformationMatrix"]},
                    ]}},
                },
            },
        },
    },
    "patternProperties": {"^\\+": {}},
    "additionalProperties": False,
}


@dataclasses.dataclass
class BuildingSolid:
    """One building as a CityJSON Solid with one outer shell.

    ``faces[i]`` is a list of rings (outer first, then holes), each a list of indices
    into ``vertices`` ([V, 3] float64, metres), ordered counter-clockwise seen from
    outside; ``semantics[i]`` is the face's semantic surface type.
    """

    id: str
    vertices: np.ndarray
    faces: list[list[list[int]]]
    semantics: list[str]
    attributes: dict = dataclasses.field(default_factory=dict)
    lod: str = "2.2"


CITYJSON_SCALE = 0.001     # metres per integer unit in the files gsrecon writes


def quantize_solid(b: BuildingSolid, scale: float = CITYJSON_SCALE) -> BuildingSolid:
    """``b`` as ``write_cityjson`` stores it: vertices on the ``scale`` grid, vertices landing on one grid
    point merged, repeated ring vertices dropped, rings (and faces) left with fewer than 3 vertices
    dropped. A solid checked after this is the solid the file holds (a face notch or a wall thinner than
    half a millimetre does not survive the file's integer coordinates)."""
    q = np.round(np.asarray(b.vertices) / scale).astype(np.int64)
    uniq, inv = np.unique(q, axis=0, return_inverse=True)
    inv = inv.ravel()
    faces, semantics = [], []
    for face, sem in zip(b.faces, b.semantics):
        rings = []
        for k, ring in enumerate(face):
            r = [int(inv[i]) for i in ring]
            r = [v for j, v in enumerate(r) if v != r[j - 1]]
            if len(r) >= 3:
                rings.append(r)
            elif k == 0:
                rings = []
                break
        if rings:
            faces.append(rings)
            semantics.append(sem)
    return BuildingSolid(id=b.id, vertices=uniq.astype(np.float64) * scale, faces=faces, semantics=semantics,
                         attributes=b.attributes, lod=b.lod)


def write_cityjson(path, buildings: list[BuildingSolid], *, scale: float = CITYJSON_SCALE,
                   metadata: dict | None = None) -> None:
    """Write ``buildings`` as CityJSON 2.0 with integer vertices (``scale`` metres per unit)."""
    all_v = np.concatenate([b.vertices for b in buildings]) if buildings else np.zeros((0, 3))
    translate = np.floor(all_v.min(axis=0)) if len(all_v) else np.zeros(3)
    key_to_index: dict[tuple, int] = {}
    vertices: list[list[int]] = []
    city_objects = {}
    for b in buildings:
        q = np.round((b.vertices - translate) / scale).astype(np.int64)
        local = []
        for row in q:
            k = (int(row[0]), int(row[1]), int(row[2]))
            if k not in key_to_index:
                key_to_index[k] = len(vertices)
                vertices.append(list(k))
            local.append(key_to_index[k])
        surfaces = sorted(set(b.semantics))
        boundaries = [[[[local[i] for i in ring] for ring in face] for face in b.faces]]
        city_objects[b.id] = {
            "type": "Building",
            "attributes": b.attributes,
            "geographicalExtent": [*map(float, b.vertices.min(axis=0)), *map(float, b.vertices.max(axis=0))],
            "geometry": [{
                "type": "Solid", "lod": b.lod, "boundaries": boundaries,
                "semantics": {"surfaces": [{"type": s} for s in surfaces],
                              "values": [[surfaces.index(s) for s in b.semantics]]},
            }],
        }
    doc = {"type": "CityJSON", "version": "2.0",
           "transform": {"scale": [scale] * 3, "translate": [float(t) for t in translate]},
           "metadata": metadata or {}, "CityObjects": city_objects, "vertices": vertices}
    write_json(path, doc, indent=None)


def read_cityjson(path) -> list[BuildingSolid]:
    """Buildings (first Solid geometry of each Building) of a CityJSON file."""
    doc = read_json(path)
    if doc.get("type") != "CityJSON":
        raise InputDataError(f"{path}: not a CityJSON file (type is {doc.get('type')!r})")
    tr = doc.get("transform", {"scale": [1, 1, 1], "translate": [0, 0, 0]})
    verts = (np.asarray(doc["vertices"], dtype=np.float64).reshape(-1, 3) * np.asarray(tr["scale"])
             + np.asarray(tr["translate"]))
    out = []
    for oid, obj in doc["CityObjects"].items():
        if obj.get("type") != "Building":
            continue
        for g in obj.get("geometry", []):
            if g["type"] != "Solid":
                continue
            shell = g["boundaries"][0]
            used = sorted({i for face in shell for ring in face for i in ring})
            remap = {old: new for new, old in enumerate(used)}
            faces = [[[remap[i] for i in ring] for ring in face] for face in shell]
            sem = g.get("semantics")
            if sem:
                types = [s["type"] for s in sem["surfaces"]]
                labels = [types[v] if v is not None else "" for v in sem["values"][0]]
            else:
                labels = [""] * len(faces)
            out.append(BuildingSolid(oid, verts[used], faces, labels, obj.get("attributes", {}), g["lod"]))
            break
    return out


def face_normal(points: np.ndarray) -> np.ndarray:
    """Newell normal (unit) of a polygon ring [K, 3]; CCW seen from the side it points to."""
    p = np.asarray(points, dtype=np.float64)
    q = np.concatenate([p[1:], p[:1]])
    n = (((p[:, [1, 2, 0]] - q[:, [1, 2, 0]]) * (p[:, [2, 0, 1]] + q[:, [2, 0, 1]]))).sum(axis=0)
    norm = math.sqrt(float(n @ n))
    return n / norm if norm > 0 else n


def face_rings_2d(vertices: np.ndarray, face: list[list[int]]) -> list[np.ndarray] | None:
    """The face's rings in its own plane, in a frame (u, v) with u x v = the face normal (CCW rings stay
    CCW); None for a face without area."""
    n = face_normal(vertices[np.asarray(face[0])])
    if not np.linalg.norm(n) > 0:
        return None
    # u = a x n for a the x (or y) axis, v = n x u: written out (np.cross costs more than the rest)
    if abs(n[0]) < 0.9:
        u = np.array([0.0, -n[2], n[1]])
    else:
        u = np.array([n[2], 0.0, -n[0]])
    u /= math.sqrt(u @ u)
    v = np.array([n[1] * u[2] - n[2] * u[1], n[2] * u[0] - n[0] * u[2], n[0] * u[1] - n[1] * u[0]])
    uv = np.column_stack([u, v])
    return [vertices[np.asarray(r)] @ uv for r in face]


def triangulate_face(vertices: np.ndarray, face: list[list[int]],
                     rings2d: list[np.ndarray] | None = None) -> list[tuple[int, int, int]]:
    """Triangles (vertex indices, same orientation as the face) of a planar polygon with holes.

    A strictly convex face without holes (a wall, most roof faces) is a fan from its first vertex; any
    other uses a constrained Delaunay triangulation (shapely/GEOS) in the face's plane. No vertex is
    added, so neighbouring faces stay conforming. ``rings2d``: :func:`face_rings_2d` of the face, when the
    caller has it.
    """
    if rings2d is None:
        rings2d = face_rings_2d(vertices, face)
    if rings2d is None:
        raise InputDataError("degenerate face (no area: all its vertices on one line)")
    if len(face[0]) == 3 and len(face) == 1:
        return [tuple(face[0])]
    # walls, most roof faces: a fan, no GEOS (a vertex on a straight edge would make a sliver of the fan)
    if len(face) == 1 and _strictly_convex(rings2d[0]) and not _straight(rings2d[0]).any():
        r = face[0]
        return [(r[0], r[i], r[i + 1]) for i in range(1, len(r) - 1)]
    return _cdt_triangles(face, rings2d)


def _strictly_convex(xy: np.ndarray) -> bool:
    """A ring turning left at every vertex by more than a sliver (CCW, no collinear vertex), once around:
    a simple convex polygon (a star polygon also turns left everywhere, but twice around)."""
    e = np.concatenate([xy[1:], xy[:1]]) - xy
    e_next = np.concatenate([e[1:], e[:1]])
    cross = e[:, 0] * e_next[:, 1] - e[:, 1] * e_next[:, 0]
    scale = float(np.max(np.abs(e))) ** 2
    if not (scale > 0 and (cross > 1e-9 * scale).all()):
        return False
    turning = np.arctan2(cross, np.einsum("ij,ij->i", e, e_next)).sum()
    return bool(turning < 3 * np.pi)


STRAIGHT_M = 1e-3     # a ring vertex this close to the line through its neighbours is on a straight edge


def _straight(xy: np.ndarray, tol_m: float = STRAIGHT_M) -> np.ndarray:
    """Which vertices of a ring [K, 2] lie on the straight edge between their neighbours (within ``tol_m``
    of the segment joining them, between them and on neither): vertices that split an edge the neighbouring
    face shares. A vertex on a neighbour (a repeated vertex, an edge of no length) splits nothing."""
    prev, nxt = np.roll(xy, 1, axis=0), np.roll(xy, -1, axis=0)
    e = nxt - prev
    length = np.hypot(e[:, 0], e[:, 1])
    w = xy - prev
    off = np.abs(e[:, 0] * w[:, 1] - e[:, 1] * w[:, 0]) / np.maximum(length, 1e-300)
    along = (e[:, 0] * w[:, 0] + e[:, 1] * w[:, 1]) / np.maximum(length ** 2, 1e-300)
    apart = (np.hypot(w[:, 0], w[:, 1]) > tol_m) & (np.hypot(*(nxt - xy).T) > tol_m)
    return (length > 0) & (off <= tol_m) & (along > 0) & (along < 1) & apart


def _cdt_triangles(face: list[list[int]], rings2d: list[np.ndarray]) -> list[tuple[int, int, int]]:
    """Triangles of any planar polygon with holes: GEOS's constrained Delaunay triangulation in the face's
    plane, mapped back to the face's vertices.

    A vertex on a straight edge (:func:`_straight`: where a neighbouring face splits the edge) is left out
    of the triangulation and put back by splitting the triangle on that edge: triangulated with it, it
    gives a sliver of no area and an edge across it that the neighbouring face may triangulate too — an
    edge of four triangles, and a shell no check calls closed. Where the rings without those vertices are
    no polygon GEOS triangulates, every vertex is triangulated."""
    try:
        keep = [~_straight(xy) if len(ring) > 3 else np.ones(len(ring), dtype=bool) for ring, xy in zip(face, rings2d)]
        if all(k.sum() >= 3 for k in keep) and not all(k.all() for k in keep):
            return _cdt_kept(face, rings2d, keep)
    except InputDataError:
        pass
    return _cdt_kept(face, rings2d, [np.ones(len(r), dtype=bool) for r in face])


def _cdt_kept(face: list[list[int]], rings2d: list[np.ndarray], keep: list[np.ndarray]) -> list[tuple[int, int, int]]:
    """:func:`_cdt_triangles` of the ring vertices ``keep`` selects, the others put back on their edges."""
    import shapely

    chains = {}          # chains[(u, v)]: the left-out vertices between kept u and v, in ring order
    lookup = {}
    for ring, xy, k in zip(face, rings2d, keep):
        kept = [i for i in range(len(ring)) if k[i]]
        for a, b in zip(kept, kept[1:] + kept[:1]):
            between = [ring[i % len(ring)] for i in range(a + 1, b if b > a else b + len(ring))]
            between = [x for x in between if x not in (ring[a], ring[b])]     # a repeated end splits nothing
            if between:
                chains[(ring[a], ring[b])] = between
        for i in kept:
            lookup[(round(float(xy[i, 0]), 7), round(float(xy[i, 1]), 7))] = ring[i]
    poly = shapely.Polygon(rings2d[0][keep[0]], [xy[k] for xy, k in zip(rings2d[1:], keep[1:])])
    try:
        tris = shapely.constrained_delaunay_triangles(poly)
    except shapely.errors.GEOSException as e:
        raise InputDataError(f"face cannot be triangulated ({e}; a self-intersecting ring?)") from None
    out = []
    for t in tris.geoms:
        coords = np.asarray(t.exterior.coords)[:3]
        try:
            idx = [lookup[(round(float(x), 7), round(float(y), 7))] for x, y in coords]
        except KeyError:
            raise InputDataError("face triangulation added a vertex (self-intersecting face?)") from None
        # keep orientation: CCW in the (u, v) frame
        (x0, y0), (x1, y1), (x2, y2) = coords
        if (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0) < 0:
            idx = [idx[0], idx[2], idx[1]]
        out.extend(_split_on_chains(tuple(idx), chains))
    return out


def _split_on_chains(tri: tuple[int, int, int], chains: dict) -> list[tuple[int, int, int]]:
    """``tri`` (CCW) fanned from its opposite vertex over the straight vertices of its boundary edges."""
    for k in range(3):
        u, v, w = tri[k], tri[(k + 1) % 3], tri[(k + 2) % 3]
        chain = chains.get((u, v))
        if chain:
            pts = [u, *chain, v]
            out = []
            for a, b in zip(pts, pts[1:]):
                out.extend(_split_on_chains((a, b, w), chains))
            return out
    return [tri]


def solid_to_trimesh(b: BuildingSolid, rings2d: list | None = None):
    """The solid's triangle mesh (``rings2d``: every face's :func:`face_rings_2d`, when the caller has them),
    without the pairs of triangles that cancel (:func:`cancelling_triangles`)."""
    import trimesh

    rings2d = [face_rings_2d(b.vertices, f) for f in b.faces] if rings2d is None else rings2d
    tris = np.asarray([t for face, r in zip(b.faces, rings2d) for t in triangulate_face(b.vertices, face, r)],
                      dtype=np.int64).reshape(-1, 3)
    return trimesh.Trimesh(vertices=b.vertices, faces=tris[~cancelling_triangles(tris, b.vertices)], process=True)


def cancelling_triangles(tris: np.ndarray, vertices: np.ndarray, thin_m: float = CITYJSON_SCALE) -> np.ndarray:
    """Which of the triangles ``tris`` [T, 3] (indices into ``vertices``) are slivers thinner than ``thin_m``
    (the file's grid) that come in pairs on the same three vertices with opposite windings: what the
    triangulations of two faces sharing a run of nearly collinear boundary vertices both cut from it (two
    roofs meeting along a 14 mm edge through a vertex 1 mm from one end, on the 1 mm grid). Such a pair is
    one piece of surface seen from both sides, enclosing nothing; kept, it hangs off the shell as a fin and
    puts a third and fourth triangle on an edge of the faces around it. Each such pair is dropped whole. A
    thicker pair (two faces lying on each other: a double wall) and a triangle repeated with the same
    winding are kept: defects of the faces themselves, for the check to see."""
    out = np.zeros(len(tris), dtype=bool)
    if len(tris) < 2:
        return out
    v = np.asarray(vertices, dtype=np.float64)[tris]                                # [T, 3, 3]
    area2 = np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)   # twice the area
    longest = np.max(np.linalg.norm(v - np.roll(v, 1, axis=1), axis=2), axis=1)
    thin = area2 < thin_m * np.maximum(longest, 1e-12)                              # its least altitude < thin_m
    key = np.sort(tris, axis=1)
    # the winding: the rotation that puts the smallest index first, then whether the other two ascend
    first = np.argmin(tris, axis=1)
    rolled = np.stack([tris[np.arange(len(tris)), (first + k) % 3] for k in range(3)], axis=1)
    ascending = rolled[:, 1] < rolled[:, 2]
    _, inv = np.unique(key, axis=0, return_inverse=True)
    inv = inv.ravel()
    for g in np.flatnonzero(np.bincount(inv[thin], minlength=int(inv.max()) + 1) >= 2):
        members = np.flatnonzero((inv == g) & thin)
        up, down = members[ascending[members]], members[~ascending[members]]
        n = min(len(up), len(down))
        out[up[:n]] = True
        out[down[:n]] = True
    return out


def check_solid(b: BuildingSolid) -> list[str]:
    """Problems that make ``b`` an invalid solid (empty list when valid)."""
    problems = []
    rings2d = [face_rings_2d(b.vertices, f) if all(len(r) >= 3 for r in f) else None for f in b.faces]
    try:
        mesh = solid_to_trimesh(b, rings2d)
    except InputDataError as e:
        return [f"{b.id}: {e}"]
    if not mesh.is_watertight:
        problems.append(f"{b.id}: shell is not closed/watertight")
    if not mesh.is_winding_consistent:
        problems.append(f"{b.id}: faces are not consistently oriented")
    if mesh.is_watertight and mesh.volume <= 0:
        problems.append(f"{b.id}: shell is oriented inwards (volume {mesh.volume:.3f} m^3)")
    if len(mesh.split(only_watertight=False)) != 1:
        problems.append(f"{b.id}: shell has several disconnected parts")
    bad = [k for k, (f, r) in enumerate(zip(b.faces, rings2d)) if not _face_is_simple(f, r)]
    if bad:
        problems.append(f"{b.id}: face(s) {', '.join(map(str, bad[:5]))} self-intersect in their plane")
    return problems


def _face_is_simple(face: list[list[int]], rings2d: list[np.ndarray] | None) -> bool:
    """The face's rings in its own plane (:func:`face_rings_2d`) make a valid polygon (no ring crossing or
    touching itself); a single strictly convex ring is one without asking GEOS."""
    import shapely

    if rings2d is None or any(len(r) < 3 for r in face):
        return False
    if len(face) == 1 and _strictly_convex(rings2d[0]):
        return True
    try:
        return bool(shapely.Polygon(rings2d[0], rings2d[1:]).is_valid)
    except shapely.errors.GEOSException:       # a ring that cannot close (all its points on one spot)
        return False


def validate_cityjson(path, *, check_geometry: bool = True) -> list[str]:
    """All problems found in a CityJSON file: schema, references, solid validity."""
    import jsonschema

    doc = read_json(path)
    validator = jsonschema.Draft202012Validator(CITYJSON_SCHEMA)
    problems = [f"schema: {'/'.join(map(str, e.absolute_path)) or '(root)'}: {e.message}"
                for e in validator.iter_errors(doc)]
    if problems:
        return problems
    nv = len(doc["vertices"])
    for oid, obj in doc["CityObjects"].items():
        for gi, g in enumerate(obj.get("geometry", [])):
            def walk(node):
                for x in node:
                    if isinstance(x, list):
                        yield from walk(x)
                    else:
                        yield x
            bad = [i for i in walk(g["boundaries"]) if i >= nv]
            if bad:
                problems.append(f"{oid} geometry {gi}: vertex index {bad[0]} >= {nv} vertices")
            sem = g.get("semantics")
            if sem and g["type"] == "Solid":
                for s_i, (shell, vals) in enumerate(zip(g["boundaries"], sem["values"] or [])):
                    if vals is not None and len(vals) != len(shell):
                        problems.append(f"{oid} geometry {gi} shell {s_i}: {len(vals)} semantic values "
                                        f"for {len(shell)} surfaces")
                    if vals is not None and any(v is not None and v >= len(sem["surfaces"]) for v in vals):
                        problems.append(f"{oid} geometry {gi}: semantic value out of range")
    if check_geometry and not problems:
        for b in read_cityjson(path):
            problems.extend(check_solid(b))
    return problems
