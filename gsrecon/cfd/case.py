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

Physics. Steady RANS, k-ω SST, simpleFoam. Inlet: the log-law ABL of friction velocity
u* = κ U_ref / ln((z_ref + z0) / z0) (``atmBoundaryLayerInletVelocity`` and ``…InletK``; ω = u* /
(κ √Cμ (z + z0)) by ``exprFixedValue``, which v1912 needs since it has no ω inlet condition). Outlet:
fixed pressure. Sides and top: slip. Ground: rough wall functions (``nutkAtmRoughWallFunction``, z0);
buildings: smooth wall functions. Second-order (linear-upwind) convection, SIMPLE with residual control
at ``tolerance``.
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

from gsrecon.cfd.foam import Raw, write_dict
from gsrecon.cfd.geometry import Geometry, footprints
from gsrecon.core.errors import ConfigError, InputDataError

log = logging.getLogger(__name__)

KAPPA = 0.41
CMU = 0.09
NU_AIR = 1.5e-5
CELLS = {"coarse": 1, "base": 0, "fine": -1}     # exponent of the refinement ratio on every mesh length


@dataclasses.dataclass(frozen=True)
class CfdConfig:
    directions_deg: tuple[float, ...] = (270.0,)   # where the wind comes from, clockwise from north
    cells: str = "coarse"                          # coarse | base | fine (lengths x r, x 1, / r)
    refinement_ratio: float = 1.3
    cell_m: float = 0.0                 # background cell of the base mesh; 0: H / 3
    building_cell_m: float = 0.0        # wanted cell at the buildings on the base mesh; 0: H / 6
    first_cell_m: float = 0.0           # first cell above the ground on the base mesh; 0: cell_m / 4
    upwind_h: float = 5.0
    side_h: float = 5.0
    downstream_h: float = 15.0
    height_h: float = 6.0
    max_blockage: float = 0.03
    u_ref_ms: float = 5.0               # reference speed at z_ref_m (the paper's 5 m/s at 10 m)
    z_ref_m: float = 10.0
    z0_m: float = 0.1                   # aerodynamic roughness of the terrain
    iterations: int = 500
    tolerance: float = 1e-4             # residual control (the paper's 1e-6 is for long runs)
    write_every: int = 100              # iterations between written times (a killed run resumes from the last)
    probe_height_m: float = 2.0         # pedestrian level
    monitor_spacing_m: float = 0.0      # monitoring points on a grid in the densified zone; 0: twice the base
                                        # mesh's cell at the buildings
    processes: int = 1                  # MPI ranks of snappyHexMesh and simpleFoam
    trees: bool = True                  # tree crowns (when given) as canopy drag
    tree_drag_cd: float = 0.2           # canopy drag coefficient C_d
    leaf_area_density: float = 1.0      # a, m2 of leaves per m3 of crown

    def __post_init__(self):
        if self.cells not in CELLS:
            raise ConfigError(f"cfd.cells must be one of {', '.join(CELLS)}, got {self.cells!r}")
        if not self.directions_deg:
            raise ConfigError("cfd.directions_deg needs at least one direction")
        if self.refinement_ratio <= 1 or self.u_ref_ms <= 0 or self.z0_m <= 0 or self.z_ref_m <= 0:
            raise ConfigError("cfd: refinement_ratio > 1, u_ref_ms > 0, z0_m > 0, z_ref_m > 0 required")
        if min(self.upwind_h, self.side_h, self.downstream_h, self.height_h) <= 0:
            raise ConfigError("cfd: the domain's upwind_h, side_h, downstream_h and height_h must be > 0")
        if self.iterations < 1 or self.write_every < 1 or self.processes < 1:
            raise ConfigError("cfd: iterations, write_every and processes must be >= 1")
        if min(self.cell_m, self.building_cell_m, self.first_cell_m, self.monitor_spacing_m) < 0:
            raise ConfigError("cfd: cell sizes and the monitor spacing must be >= 0 (0: from H)")


def friction_velocity(cfg: CfdConfig) -> float:
    return KAPPA * cfg.u_ref_ms / math.log((cfg.z_ref_m + cfg.z0_m) / cfg.z0_m)


def log_law(z, cfg: CfdConfig):
    """The inflow's speed at heights ``z`` above the ground (m/s)."""
    return friction_velocity(cfg) / KAPPA * np.log((np.asarray(z, float) + cfg.z0_m) / cfg.z0_m)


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
    tri = case / "constant" / "triSurface"
    tri.mkdir(parents=True, exist_ok=True)
    trimesh.util.concatenate(meshes).export(str(tri / "buildings.stl"), file_type="stl_ascii")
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
    _write_physics(case, cfg, probes)
    crowns = _write_trees(case, geom, R, centre, cfg)
    world = np.column_stack([grid[:, :2] + centre[:2], grid[:, 2] + centre[2]])
    info = {"direction_deg": direction_deg, "cells": cfg.cells, "rotation": R.tolist(), "origin": centre.tolist(),
            "crs_wkt": geom.crs_wkt, "buildings": geom.ids, "domain": dataclasses.asdict(dom),
            "mesh": {**dataclasses.asdict(sizes), "background": [nx, ny, nz],
                     "background_cells": nx * ny * nz},
            "u_star_ms": friction_velocity(cfg), "config": dataclasses.asdict(cfg), "trees": crowns,
            "probes_case": probes.tolist(), "probes_world": world.tolist()}
    (case / "case.json").write_text(json.dumps(info, indent=1))
    return info


def _write_trees(case: pathlib.Path, geom: Geometry, R: np.ndarray, centre: np.ndarray, cfg: CfdConfig) -> int:
    """Tree crowns as vertical cylinders of cells (``system/topoSetDict``, the cell zone ``trees``) with the
    canopy drag S_u = -C_d a |U| U (``constant/fvOptions``: explicitPorositySource, Darcy-Forchheimer with
    d = 0 and f = 2 C_d a in every direction). Returns the number of crowns."""
    if not cfg.trees or len(geom.trees) == 0:
        return 0
    actions = []
    for i, (x, y, r, z0, z1) in enumerate(geom.trees):
        cx, cy = (np.array([x, y]) - centre[:2]) @ R.T
        actions.append(f"    {{ name treeCells; type cellSet; action {'new' if i == 0 else 'add'}; source cylinderToCell; "
                       f"p1 ({cx:.3f} {cy:.3f} {z0 - centre[2]:.3f}); p2 ({cx:.3f} {cy:.3f} {z1 - centre[2]:.3f}); "
                       f"radius {r:.3f}; }}")
    actions.append("    { name trees; type cellZoneSet; action new; source setToCellZone; set treeCells; }")
    write_dict(case / "system/topoSetDict", {"actions": Raw("(\n" + "\n".join(actions) + "\n)")})
    f = 2 * cfg.tree_drag_cd * cfg.leaf_area_density
    write_dict(case / "constant/fvOptions", {"canopy": {
        "type": "explicitPorositySource",
        "explicitPorositySourceCoeffs": {
            "selectionMode": "cellZone", "cellZone": "trees", "type": "DarcyForchheimer",
            "d": (0, 0, 0), "f": (f, f, f),
            "coordinateSystem": {"origin": (0, 0, 0), "rotation": {"type": "none"}}}}})
    return len(geom.trees)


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
    _write_physics(case, cfg, probes)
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


def _write_physics(case: pathlib.Path, cfg: CfdConfig, probes: np.ndarray) -> None:
    us = friction_velocity(cfg)
    k_in = us ** 2 / math.sqrt(CMU)
    z0 = cfg.z0_m
    abl = {"flowDir": (1, 0, 0), "zDir": (0, 0, 1), "Uref": cfg.u_ref_ms, "Zref": cfg.z_ref_m,
           "z0": Raw(f"uniform {z0:g}"), "zGround": Raw("uniform 0")}
    slip = {"type": "slip"}
    walls = ("ground", "buildings")

    def field(name, cls, dims, internal, inlet, outlet, wall):
        bf = {"inlet": inlet, "outlet": outlet, "sides": slip, "top": slip}
        bf.update({w: wall(w) for w in walls})
        write_dict(case / "0" / name, {"dimensions": Raw(dims), "internalField": Raw(internal), "boundaryField": bf},
                   cls=cls, location="0")

    u_init = f"uniform ({cfg.u_ref_ms:g} 0 0)"
    field("U", "volVectorField", "[0 1 -1 0 0 0 0]", u_init,
          {"type": "atmBoundaryLayerInletVelocity", **abl, "value": Raw(u_init)},
          {"type": "inletOutlet", "inletValue": Raw("uniform (0 0 0)"), "value": Raw(u_init)},
          lambda w: {"type": "noSlip"})
    field("p", "volScalarField", "[0 2 -2 0 0 0 0]", "uniform 0", {"type": "zeroGradient"},
          {"type": "fixedValue", "value": Raw("uniform 0")}, lambda w: {"type": "zeroGradient"})
    field("k", "volScalarField", "[0 2 -2 0 0 0 0]", f"uniform {k_in:.6g}",
          {"type": "atmBoundaryLayerInletK", **abl, "value": Raw(f"uniform {k_in:.6g}")},
          {"type": "inletOutlet", "inletValue": Raw(f"uniform {k_in:.6g}"), "value": Raw(f"uniform {k_in:.6g}")},
          lambda w: {"type": "kqRWallFunction", "value": Raw(f"uniform {k_in:.6g}")})
    om = us / (KAPPA * math.sqrt(CMU))
    w_init = om / (cfg.z_ref_m + z0)
    field("omega", "volScalarField", "[0 0 -1 0 0 0 0]", f"uniform {w_init:.6g}",
          {"type": "exprFixedValue", "value": Raw(f"uniform {w_init:.6g}"),
           "valueExpr": Raw(f'"{om:.8g} / (pos().z() + {z0:g})"')},
          {"type": "inletOutlet", "inletValue": Raw(f"uniform {w_init:.6g}"), "value": Raw(f"uniform {w_init:.6g}")},
          lambda w: {"type": "omegaWallFunction", "value": Raw(f"uniform {w_init:.6g}")})
    field("nut", "volScalarField", "[0 2 -1 0 0 0 0]", "uniform 0", {"type": "calculated", "value": Raw("uniform 0")},
          {"type": "calculated", "value": Raw("uniform 0")},
          lambda w: ({"type": "nutkAtmRoughWallFunction", "z0": Raw(f"uniform {z0:g}"), "value": Raw("uniform 0")}
                     if w == "ground" else {"type": "nutkWallFunction", "value": Raw("uniform 0")}))
    write_dict(case / "constant/transportProperties", {"transportModel": "Newtonian", "nu": NU_AIR})
    write_dict(case / "constant/turbulenceProperties", {
        "simulationType": "RAS", "RAS": {"RASModel": "kOmegaSST", "turbulence": "on", "printCoeffs": "off"}})
    probe_list = Raw("(\n" + "\n".join(f"        ({x:.4f} {y:.4f} {z:.4f})" for x, y, z in probes) + "\n    )")
    write_dict(case / "system/controlDict", {
        "application": "simpleFoam", "libs": Raw('("libatmosphericModels.so")'),
        "startFrom": "latestTime", "startTime": 0, "stopAt": "endTime", "endTime": cfg.iterations, "deltaT": 1,
        "writeControl": "timeStep", "writeInterval": min(cfg.write_every, cfg.iterations), "purgeWrite": 2, "writeFormat": "ascii",
        "writePrecision": 8, "writeCompression": "off", "timeFormat": "general", "timePrecision": 6,
        "runTimeModifiable": "false",
        "functions": {"probes": {"type": "probes", "libs": Raw('("libsampling.so")'), "writeControl": "timeStep",
                                 "writeInterval": 1,
                                 "fields": Raw("(U k)"), "probeLocations": probe_list}},
    })
    grads = {"default": Raw("Gauss linear")}
    grads.update({f"grad({f})": Raw("cellLimited Gauss linear 1") for f in ("U", "k", "omega")})
    write_dict(case / "system/fvSchemes", {
        "ddtSchemes": {"default": "steadyState"}, "gradSchemes": grads,
        "divSchemes": {"default": "none", "div(phi,U)": Raw("bounded Gauss linearUpwind grad(U)"),
                       "div(phi,k)": Raw("bounded Gauss linearUpwind grad(k)"),
                       "div(phi,omega)": Raw("bounded Gauss linearUpwind grad(omega)"),
                       "div((nuEff*dev2(T(grad(U)))))": Raw("Gauss linear")},
        "laplacianSchemes": {"default": Raw("Gauss linear limited corrected 0.33")},
        "interpolationSchemes": {"default": "linear"}, "snGradSchemes": {"default": Raw("limited corrected 0.33")},
        "wallDist": {"method": "meshWave"}})
    smooth = {"solver": "smoothSolver", "smoother": "GaussSeidel", "tolerance": 1e-8, "relTol": 0.1, "nSweeps": 1}
    tol = cfg.tolerance
    write_dict(case / "system/fvSolution", {
        "solvers": {"p": {"solver": "GAMG", "smoother": "GaussSeidel", "tolerance": 1e-7, "relTol": 0.1},
                    '"(U|k|omega)"': smooth},
        "SIMPLE": {"nNonOrthogonalCorrectors": 0, "consistent": "yes",
                   "residualControl": {"p": tol, "U": tol, '"(k|omega)"': tol}},
        "relaxationFactors": {"fields": {"p": 1.0}, "equations": {"U": 0.9, '"(k|omega)"': 0.7}},
    })
    write_dict(case / "system/decomposeParDict", {"numberOfSubdomains": cfg.processes, "method": "hierarchical",
                                                  "coeffs": {"n": (cfg.processes, 1, 1), "order": "xyz"}})
