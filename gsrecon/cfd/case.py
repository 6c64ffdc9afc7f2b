"""``gsrecon cfd case``: an OpenFOAM case of the wind around our buildings, sized by the best-practice
guidelines (Franke et al. 2011, Tominaga et al. 2008; the splatting paper's section 4).

Frame. The wind direction θ is where the wind comes from, in degrees clockwise from north (the
meteorological convention: 270 is a west wind). Each direction is its own case: the geometry is rotated
about the centre of the buildings so that the wind always blows along +x, and moved so that the centre
lies at x = y = 0 and the ground at z = 0 (``case.json`` keeps the rotation and the offset, and the
monitoring points in both frames). Rotating the geometry, not the inflow, keeps the inlet, outlet and
side patches on the faces of one block and the mesh aligned with the flow.

Domain. H is the tallest building above the ground. The densified zone is a vertical cylinder over all
buildings (radius R: the farthest building corner from the centre, plus one H/2). The domain reaches
``upwind_h`` H upwind of the cylinder, ``side_h`` H beside it, ``downstream_h`` H behind it and
``height_h`` H above the ground. The blockage ratio (the buildings' silhouette on the inflow section over
that section) above ``max_blockage`` widens the sides and raises the top until it is met, with a warning.

Mesh. A blockMesh background of cubes of ``cell_m`` (graded towards the ground: the first cell is
``first_cell_m`` high and the cells grow by at most 1.2 a layer up to ``cell_m``), snappyHexMesh
refinement inside the cylinder and at the buildings' surfaces, down to the wanted cell at the buildings
(levels: log2 of background over wanted cell); no layers. ``cells`` coarse / base / fine scale every
length of the mesh by r = ``refinement_ratio`` (1.3), so the three meshes of the GCI share their
refinement ratio.

Terrain. With a DTM the ground follows its relief inside the densified zone and fades to flat beyond it
(:mod:`gsrecon.cfd.terrain`); the buildings' bases are sunk below the ground under them. Without one the
ground is flat at the buildings' ground height.

Physics (:mod:`gsrecon.cfd.physics`). Steady RANS with simpleFoam: k-ω SST, or k-ε with the Lopes da
Costa canopy sources; the log-law ABL inflow; the trees as canopies.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import pathlib

import numpy as np
import shapely
import trimesh

from gsrecon.cfd.config import CELLS, CfdConfig, friction_velocity, log_law  # noqa: F401 (the case's API)
from gsrecon.cfd.foam import Raw, write_dict
from gsrecon.cfd.geometry import Geometry, footprints
from gsrecon.cfd.physics import write_canopies, write_physics
from gsrecon.cfd.terrain import DtmSampler, case_terrain, sink_bases, terrain_mesh
from gsrecon.core.errors import InputDataError

log = logging.getLogger(__name__)

def flow_rotation(direction_deg: float) -> np.ndarray:
    """The 2x2 rotation taking world (east, north) to the case frame, where the wind from
    ``direction_deg`` blows along +x."""
    t = math.radians(direction_deg)
    to = np.array([-math.sin(t), -math.cos(t)])           # where the wind goes
    a = -math.atan2(to[1], to[0])
    return np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])


@dataclasses.dataclass
class Domain:
    """The case's box in its own frame (flow along +x, buildings' centre at x = y = 0, ground z = 0)."""

    x: tuple[float, float]
    y: tuple[float, float]
    z_top: float
    radius_m: float
    tallest_m: float
    blockage: float
    enlarged: bool


def case_geometry(geom: Geometry, direction_deg: float) -> tuple[list[trimesh.Trimesh], np.ndarray, np.ndarray]:
    """The buildings moved into the case frame of ``direction_deg``; also the rotation and the world
    point (centre x, y, ground z) that became the origin."""
    allv = np.concatenate([m.vertices for m in geom.meshes])
    lo, hi = allv[:, :2].min(0), allv[:, :2].max(0)
    centre = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, geom.ground_z])
    R = flow_rotation(direction_deg)
    out = []
    for m in geom.meshes:
        v = m.vertices - centre
        v = np.column_stack([v[:, :2] @ R.T, v[:, 2]])
        out.append(trimesh.Trimesh(v, m.faces, process=False))
    return out, R, centre


def blockage_ratio(meshes: list[trimesh.Trimesh], width: float, height: float) -> float:
    """The buildings' silhouette on the inflow section (the y-z plane) over that section's area."""
    shapes = []
    for m in meshes:
        yz = m.vertices[:, 1:3]
        hull = shapely.MultiPoint([tuple(p) for p in yz]).convex_hull
        if hull.area > 0:
            shapes.append(hull)
    if not shapes:
        return 0.0
    return float(shapely.union_all(shapes).area / (width * height))


def plan_domain(meshes: list[trimesh.Trimesh], cfg: CfdConfig) -> Domain:
    """The domain of the guidelines around ``meshes`` (case frame), enlarged for the blockage limit."""
    allv = np.concatenate([m.vertices for m in meshes])
    H = float(allv[:, 2].max())
    if H <= 0:
        raise InputDataError("the buildings do not rise above the ground (tallest top at or below it)")
    R = float(np.hypot(allv[:, 0], allv[:, 1]).max()) + 0.5 * H
    x = (-R - cfg.upwind_h * H, R + cfg.downstream_h * H)
    half = R + cfg.side_h * H
    top = cfg.height_h * H
    block = blockage_ratio(meshes, 2 * half, top)
    enlarged = block > cfg.max_blockage
    if enlarged:
        f = math.sqrt(block / cfg.max_blockage)
        log.warning("cfd: blockage %.2f %% > %.2f %%: the sides and the top are moved out by %.3fx",
                    100 * block, 100 * cfg.max_blockage, f)
        half, top = half * f, top * f
        block = blockage_ratio(meshes, 2 * half, top)
    return Domain(x, (-half, half), top, R, H, block, enlarged)


@dataclasses.dataclass
class MeshSizes:
    cell_m: float
    first_cell_m: float
    building_cell_m: float
    building_level: int
    region_level: int


def mesh_sizes(tallest_m: float, cfg: CfdConfig) -> MeshSizes:
    s = cfg.refinement_ratio ** CELLS[cfg.cells]
    cell = (cfg.cell_m or tallest_m / 3) * s
    wanted = (cfg.building_cell_m or tallest_m / 6) * s
    first = (cfg.first_cell_m or cell / 4 / s) * s
    level = max(0, math.ceil(math.log2(cell / wanted) - 1e-9))
    return MeshSizes(cell, min(first, cell), cell / 2 ** level, level, max(0, level - 1))


def graded_layers(height: float, first: float, cell: float, growth: float = 1.2) -> tuple[int, list]:
    """Cells in z and blockMesh's multi-grading for layers growing by ``growth`` from ``first`` up to
    ``cell``, then uniform up to ``height``."""
    if first >= cell:
        n = max(1, round(height / cell))
        return n, [(1, 1, 1)]
    n1 = max(1, math.ceil(math.log(cell / first) / math.log(growth)))
    h1 = first * (growth ** n1 - 1) / (growth - 1)
    if h1 >= height:
        n = max(1, math.ceil(math.log(1 + height * (growth - 1) / first) / math.log(growth)))
        return n, [(1, 1, growth ** (n - 1))]
    n2 = max(1, round((height - h1) / cell))
    total = n1 + n2
    return total, [(h1 / height, n1 / total, growth ** (n1 - 1)), ((height - h1) / height, n2 / total, 1)]


def monitor_points(meshes: list[trimesh.Trimesh], dom: Domain, spacing: float, height: float) -> np.ndarray:
    """Points ``height`` above the ground on a grid of ``spacing`` inside the densified zone (radius
    ``dom.radius_m`` about the origin), outside every building of ``meshes`` by at least half a spacing."""
    r = dom.radius_m
    g = np.arange(-r, r + 1e-9, spacing)
    X, Y = np.meshgrid(g, g)
    pts = np.column_stack([X.ravel(), Y.ravel()])
    pts = pts[np.hypot(pts[:, 0], pts[:, 1]) <= r - 0.25 * spacing]
    foot = shapely.union_all(footprints(meshes)).buffer(0.5 * spacing)
    keep = ~shapely.contains_xy(foot, pts[:, 0], pts[:, 1])
    pts = pts[keep]
    return np.column_stack([pts, np.full(len(pts), height)])


def _inside_point(dom: Domain) -> tuple[float, float, float]:
    """A point of the fluid for snappyHexMesh: halfway between the inlet and the densified zone, off
    every cell face."""
    return (0.5 * (dom.x[0] - dom.radius_m) + 0.0123, 0.321 * dom.y[1] + 0.0171, 0.53 * dom.z_top + 0.0137)


PATCHES = {"inlet": "patch", "outlet": "patch", "sides": "patch", "top": "patch", "ground": "wall"}


def write_case(case, geom: Geometry, direction_deg: float, cfg: CfdConfig) -> dict:
    """Write the OpenFOAM case of ``direction_deg`` into ``case``; returns ``case.json``'s content."""
    case = pathlib.Path(case)
    meshes, R, centre = case_geometry(geom, direction_deg)
    dom = plan_domain(meshes, cfg)
    sizes = mesh_sizes(dom.tallest_m, cfg)
    nx = max(1, round((dom.x[1] - dom.x[0]) / sizes.cell_m))
    ny = max(1, round((dom.y[1] - dom.y[0]) / sizes.cell_m))
    nz, grading = graded_layers(dom.z_top, sizes.first_cell_m, sizes.cell_m)
    case.mkdir(parents=True, exist_ok=True)
    terrain = None
    if cfg.terrain and geom.dtm is not None:
        terrain = case_terrain(DtmSampler(geom.dtm), R, centre, x=dom.x, y=dom.y, n=(nx, ny),
                               inner_m=dom.radius_m, width_m=cfg.terrain_blend_h * dom.tallest_m)
        terrain.save(case / "terrain.npz")
    ground = terrain.at if terrain is not None else (lambda x, y: np.zeros(np.shape(x)))
    meshes = sink_bases(meshes, ground, max(0.5, sizes.first_cell_m))
    tri = case / "constant" / "triSurface"
    tri.mkdir(parents=True, exist_ok=True)
    trimesh.util.concatenate(meshes).export(str(tri / "buildings.stl"), file_type="stl_ascii")
    if terrain is not None:                                  # the ground's shape, for the record and viewers
        terrain_mesh(terrain).export(str(case / "terrain.stl"), file_type="stl_ascii")
    _write_mesh_dicts(case, dom, sizes, (nx, ny, nz), grading)
    # the same points on every mesh of a GCI sequence: the spacing does not follow ``cells``
    spacing = cfg.monitor_spacing_m or 2 * (cfg.building_cell_m or dom.tallest_m / 6)
    # a north-up grid about the centre, the same world points for every direction, rotated into this case
    north, _, _ = case_geometry(geom, 270.0)
    grid = monitor_points(north, dom, spacing, cfg.probe_height_m)
    if len(grid) == 0:
        raise InputDataError(f"no monitoring point: a grid of {spacing:.1f} m finds no open ground within "
                             f"{dom.radius_m:.1f} m of the buildings' centre (set cfd.monitor_spacing_m smaller)")
    probes = np.column_stack([grid[:, :2] @ R.T, grid[:, 2]])
    probes[:, 2] += ground(probes[:, 0], probes[:, 1])        # probe_height_m above the terrain
    write_physics(case, cfg, probes)
    crowns = np.zeros((0, 5))
    if len(geom.trees):
        xy = (geom.trees[:, :2] - centre[:2]) @ R.T
        crowns = np.column_stack([xy, geom.trees[:, 2], geom.trees[:, 3:5] - centre[2]])
    n_trees = write_canopies(case, crowns, cfg, ground)
    world = np.column_stack([grid[:, :2] + centre[:2], probes[:, 2] + centre[2]])
    info = {"direction_deg": direction_deg, "cells": cfg.cells, "rotation": R.tolist(), "origin": centre.tolist(),
            "crs_wkt": geom.crs_wkt, "buildings": geom.ids, "domain": dataclasses.asdict(dom),
            "mesh": {**dataclasses.asdict(sizes), "background": [nx, ny, nz],
                     "background_cells": nx * ny * nz},
            "terrain": {"relief_m": round(terrain.relief_m, 3), "blend_m": cfg.terrain_blend_h * dom.tallest_m}
            if terrain is not None else None,
            "u_star_ms": friction_velocity(cfg), "config": dataclasses.asdict(cfg), "trees": n_trees,
            "footprints_case": [list(f.exterior.coords) for f in footprints(meshes) if f.area > 0],
            "probes_case": probes.tolist(), "probes_world": world.tolist()}
    (case / "case.json").write_text(json.dumps(info, indent=1))
    return info


def write_empty_case(case, cfg: CfdConfig, *, length_m: float, width_m: float, height_m: float,
                     scale_m: float) -> dict:
    """The ABL over flat ground with no buildings (the guidelines' homogeneity test): a box of ``length_m``
    x ``width_m`` x ``height_m``, meshed as a case for buildings ``scale_m`` tall would be; probes at
    heights 2, 5, 10 and 20 m (where inside) half a cell from the inlet and from the outlet."""
    case = pathlib.Path(case)
    sizes = mesh_sizes(scale_m, cfg)
    dom = Domain((0.0, length_m), (-width_m / 2, width_m / 2), height_m, 0.0, scale_m, 0.0, False)
    nx, ny = max(1, round(length_m / sizes.cell_m)), max(1, round(width_m / sizes.cell_m))
    nz, grading = graded_layers(height_m, sizes.first_cell_m, sizes.cell_m)
    _write_mesh_dicts(case, dom, sizes, (nx, ny, nz), grading)
    dx = length_m / nx
    zs = [z for z in (2.0, 5.0, 10.0, 20.0) if z < height_m]
    probes = np.array([(x, 0.0, z) for x in (0.5 * dx, length_m - 0.5 * dx) for z in zs])
    write_physics(case, cfg, probes)
    info = {"empty": True, "domain": dataclasses.asdict(dom), "heights_m": zs,
            "mesh": {**dataclasses.asdict(sizes), "background": [nx, ny, nz], "background_cells": nx * ny * nz},
            "u_star_ms": friction_velocity(cfg), "config": dataclasses.asdict(cfg), "probes_case": probes.tolist()}
    (case / "case.json").write_text(json.dumps(info, indent=1))
    return info


def _write_mesh_dicts(case: pathlib.Path, dom: Domain, sizes: MeshSizes, n: tuple, grading: list) -> None:
    x0, x1 = dom.x
    y0, y1 = dom.y
    z1 = dom.z_top
    verts = [(x0, y0, 0), (x1, y0, 0), (x1, y1, 0), (x0, y1, 0), (x0, y0, z1), (x1, y0, z1), (x1, y1, z1), (x0, y1, z1)]
    zg = Raw("(" + " ".join(f"({a:.6g} {b:.6g} {c:.6g})" for a, b, c in grading) + ")")
    faces = {"inlet": [(0, 4, 7, 3)], "outlet": [(1, 2, 6, 5)], "sides": [(0, 1, 5, 4), (3, 7, 6, 2)],
             "ground": [(0, 3, 2, 1)], "top": [(4, 5, 6, 7)]}
    write_dict(case / "system/blockMeshDict", {
        "convertToMeters": 1,
        "vertices": Raw("(\n" + "\n".join(f"    ({a:.6f} {b:.6f} {c:.6f})" for a, b, c in verts) + "\n)"),
        "blocks": Raw(f"(\n    hex (0 1 2 3 4 5 6 7) ({n[0]} {n[1]} {n[2]}) simpleGrading (1 1 {zg})\n)"),
        "edges": Raw("()"),
        "boundary": Raw("(\n" + "\n".join(
            f"    {name}\n    {{\n        type {PATCHES[name]};\n        faces ({' '.join('(' + ' '.join(map(str, f)) + ')' for f in fl)});\n    }}"
            for name, fl in faces.items()) + "\n)"),
        "mergePatchPairs": Raw("()"),
    })
    write_dict(case / "system/surfaceFeatureExtractDict", {
        "buildings.stl": {"#includeEtc": Raw('"caseDicts/surface/surfaceFeatureExtractDict.cfg"')}})
    # snappyHexMesh's defaults allow boundary faces a skewness of 20; checkMesh fails above 4
    write_dict(case / "system/meshQualityDict", {"#includeEtc": Raw('"caseDicts/mesh/generation/meshQualityDict.cfg"'),
                                                 "maxBoundarySkewness": 4})
    loc = _inside_point(dom)
    L = sizes.building_level
    write_dict(case / "system/snappyHexMeshDict", {
        "#includeEtc": Raw('"caseDicts/mesh/generation/snappyHexMeshDict.cfg"'),
        "castellatedMesh": "on", "snap": "on", "addLayers": "off",
        "geometry": {
            "buildings.stl": {"type": "triSurfaceMesh", "name": "buildings"},
            "zone": {"type": "searchableCylinder", "point1": (0.0, 0.0, -1.0), "point2": (0.0, 0.0, 1.5 * dom.tallest_m),
                     "radius": dom.radius_m},
        },
        "castellatedMeshControls": {
            "features": Raw(f'(\n        {{ file "buildings.eMesh"; level {L}; }}\n    )'),
            "refinementSurfaces": {"buildings": {"level": (L, L), "patchInfo": {"type": "wall"}}},
            "refinementRegions": {"zone": {"mode": "inside", "levels": Raw(f"((1e15 {sizes.region_level}))")}},
            "locationInMesh": loc,
            "nCellsBetweenLevels": 3,
        },
        "snapControls": {"explicitFeatureSnap": True, "implicitFeatureSnap": False},
        "addLayersControls": {"layers": {}, "relativeSizes": True, "expansionRatio": 1.2,
                              "finalLayerThickness": 0.5, "minThickness": 1e-3},
        "meshQualityControls": {"#include": Raw('"meshQualityDict"')},
        "writeFlags": Raw("()"),
        "mergeTolerance": 1e-6,
    })
