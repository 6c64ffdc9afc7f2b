"""Layout of the synthetic town: terrain, roads, buildings, trees, shrubs and hedges, and cars as one triangle soup
with per-triangle semantics (what the renderer, the lidar simulators and the ground truth use)."""

from __future__ import annotations

import dataclasses
import logging
import math

import numpy as np

from gsrecon.synth.buildings import BuildingModel, make_building, union_solid
from gsrecon.synth.config import FOOTPRINTS, ROOF_TYPES, SynthConfig
from gsrecon.synth.noise import ValueNoise

log = logging.getLogger(__name__)

# per-triangle semantic codes
TERRAIN, ROOF, WALL, BUILDING_GROUND, CROWN, TRUNK, CAR, SHRUB = 1, 2, 3, 4, 5, 6, 7, 8
SEMANTIC_NAMES = {TERRAIN: "terrain", ROOF: "roof", WALL: "wall", BUILDING_GROUND: "building_ground",
                  CROWN: "tree_crown", TRUNK: "tree_trunk", CAR: "car", SHRUB: "shrub"}   # shrubs and hedges
_SURFACE_TO_SEM = {"RoofSurface": ROOF, "WallSurface": WALL, "GroundSurface": BUILDING_GROUND}


@dataclasses.dataclass
class Tree:
    id: str
    base: np.ndarray           # trunk foot (x, y, z)
    trunk_radius_m: float
    trunk_height_m: float      # up to the crown centre
    crown_center: np.ndarray
    crown_radii_m: np.ndarray  # (rx, ry, rz)
    rgb: tuple
    overhangs: list[str]       # building ids whose footprint the crown reaches over


@dataclasses.dataclass
class Shrub:
    """Low vegetation on a lawn: a bush, or a hedge along a lot's edge (an elongated bush)."""
    id: str
    kind: str                  # "shrub" or "hedge"
    base: np.ndarray           # the terrain under its centre (x, y, z)
    size_m: tuple              # (length, width, height above the terrain)
    heading_rad: float         # of the length, from +x
    rgb: tuple


@dataclasses.dataclass
class Car:
    id: str
    center: np.ndarray
    heading_rad: float
    size_m: tuple
    rgb: tuple


@dataclasses.dataclass
class Terrain:
    slope: tuple[float, float]
    relief_m: float
    noise: ValueNoise
    terrace_m: float = 0.0
    terrace_width_m: float = 30.0

    def z(self, xy: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        p = np.column_stack([xy / 30.0, np.zeros(len(xy))])
        z = (self.slope[0] * xy[:, 0] + self.slope[1] * xy[:, 1]
             + self.relief_m * (2.0 * self.noise.fbm(p, 1.0, octaves=3) - 1.0))
        if self.terrace_m > 0:
            # a staircase along x: flat treads, a smooth steep riser over the last fifth of each period
            u = xy[:, 0] / self.terrace_width_m
            r = np.clip((u - np.floor(u) - 0.8) / 0.2, 0.0, 1.0)
            z = z + self.terrace_m * (np.floor(u) + r * r * (3 - 2 * r))
        return z


@dataclasses.dataclass
class Scene:
    cfg: SynthConfig
    terrain: Terrain
    bounds: tuple[float, float, float, float]   # town xmin, ymin, xmax, ymax
    road_x: np.ndarray                          # x of north-south road centrelines
    road_y: np.ndarray                          # y of east-west road centrelines
    buildings: list[BuildingModel]
    trees: list[Tree]
    cars: list[Car]
    shrubs: list[Shrub]
    vertices: np.ndarray       # [V, 3]
    triangles: np.ndarray      # [T, 3]
    tri_semantic: np.ndarray   # [T] uint8
    tri_object: np.ndarray     # [T] int32: index into buildings / trees / cars / shrubs by semantic, -1 terrain
    terrain_vertices: np.ndarray
    terrain_triangles: np.ndarray

    @property
    def tri_normals(self) -> np.ndarray:
        v, t = self.vertices, self.triangles
        n = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)

    @property
    def mean_ground_z(self) -> float:
        xmin, ymin, xmax, ymax = self.bounds
        g = np.stack(np.meshgrid(np.linspace(xmin, xmax, 20), np.linspace(ymin, ymax, 20)), -1).reshape(-1, 2)
        return float(self.terrain.z(g).mean())


def _grid_mesh(xmin, ymin, xmax, ymax, spacing, zfun):
    nx = int(math.ceil((xmax - xmin) / spacing)) + 1
    ny = int(math.ceil((ymax - ymin) / spacing)) + 1
    xs, ys = np.linspace(xmin, xmax, nx), np.linspace(ymin, ymax, ny)
    X, Y = np.meshgrid(xs, ys)
    xy = np.column_stack([X.ravel(), Y.ravel()])
    verts = np.column_stack([xy, zfun(xy)])
    idx = np.arange(nx * ny).reshape(ny, nx)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]
    tris = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    return verts, tris


def _ellipsoid(center, radii, rng, subdivisions=2, roughness=0.15):
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=subdivisions)
    v = np.asarray(s.vertices) * (1.0 + roughness * (rng.random((len(s.vertices), 1)) - 0.5))
    return v * radii + center, np.asarray(s.faces)


def _cylinder(base, radius, height, sections=8):
    import trimesh

    c = trimesh.creation.cylinder(radius=radius, height=height, sections=sections)
    return np.asarray(c.vertices) + np.asarray(base) + [0, 0, height / 2], np.asarray(c.faces)


def _box(center, size, heading):
    import trimesh

    b = trimesh.creation.box(extents=size)
    c, s = math.cos(heading), math.sin(heading)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    return np.asarray(b.vertices) @ R.T + center, np.asarray(b.faces)


def _shrubs(cfg: SynthConfig, lots: list, footprints, trees: list[Tree], terrain: Terrain) -> list[Shrub]:
    """Bushes on the lawns (``shrubs_per_lot`` per lot, Poisson) and hedges along one edge of a share
    ``hedge_fraction`` of the lots, clear of the buildings (0.5 m) and of the tree trunks (1 m). They
    draw from a stream of their own: a town's buildings, trees and cars are those of the same town
    without them."""
    import shapely

    rng = np.random.default_rng([cfg.seed, 43])
    all_fp = shapely.union_all(footprints) if footprints else shapely.Polygon()
    trunks = [shapely.Point(t.base[0], t.base[1]) for t in trees]
    out: list[Shrub] = []

    def free(shape) -> bool:
        return (all_fp.is_empty or all_fp.distance(shape) >= 0.5) and all(shape.distance(p) >= 1.0 for p in trunks)

    def green() -> tuple:
        return (rng.uniform(0.1, 0.2), rng.uniform(0.26, 0.4), rng.uniform(0.06, 0.14))

    half = cfg.lot_size_m / 2
    for cx, cy in lots:
        if rng.random() < cfg.hedge_fraction:
            length = rng.uniform(0.6, 0.9) * cfg.lot_size_m
            width, height = rng.uniform(0.8, 1.2), rng.uniform(*cfg.hedge_height_m)
            inset = half - 0.3 - width / 2
            along = rng.uniform(-1, 1) * (cfg.lot_size_m - length) / 2
            for side in rng.permutation(4):               # the first of the lot's edges (W, E, S, N) it fits on
                x, y = ((cx - inset, cy + along), (cx + inset, cy + along), (cx + along, cy - inset),
                        (cx + along, cy + inset))[side]
                dx, dy = (width / 2, length / 2) if side < 2 else (length / 2, width / 2)
                if free(shapely.box(x - dx, y - dy, x + dx, y + dy)):
                    out.append(Shrub(f"h{len(out) + 1:04d}", "hedge", _on_terrain(x, y, terrain),
                                     (length, width, height), math.pi / 2 if side < 2 else 0.0, green()))
                    break
        for _ in range(int(rng.poisson(cfg.shrubs_per_lot))):
            size = rng.uniform(1.0, 3.0)
            height = rng.uniform(0.3, 1.5)
            for _attempt in range(20):
                x = rng.uniform(cx - half + 1.0, cx + half - 1.0)
                y = rng.uniform(cy - half + 1.0, cy + half - 1.0)
                if free(shapely.Point(x, y).buffer(size / 2)):
                    out.append(Shrub(f"s{len(out) + 1:04d}", "shrub", _on_terrain(x, y, terrain),
                                     (size, size * rng.uniform(0.7, 1.0), height), float(rng.uniform(0, math.pi)),
                                     green()))
                    break
    return out


def _on_terrain(x: float, y: float, terrain: Terrain) -> np.ndarray:
    return np.array([x, y, float(terrain.z(np.array([[x, y]]))[0])])


def _shrub_mesh(sh: Shrub, rng: np.random.Generator):
    """A bush as a rough ellipsoid standing on the terrain, its lower part buried (it must meet the
    terrain on a slope): the top ``height`` above the terrain under its centre."""
    length, width, height = sh.size_m
    rz = 0.75 * height
    v, t = _ellipsoid(np.zeros(3), np.array([length / 2, width / 2, rz]), rng, roughness=0.2)
    c, s = math.cos(sh.heading_rad), math.sin(sh.heading_rad)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    return v @ R.T + sh.base + [0.0, 0.0, height - rz], t


def _assign_types(n: int, rng: np.random.Generator) -> list[tuple[str, str]]:
    """Roof type and footprint per building: every roof type (and footprint) appears when n allows."""
    roofs = [str(r) for r in rng.permutation(ROOF_TYPES)]
    roofs = (roofs * (n // len(roofs) + 1))[:n]
    out = []
    fp_cycle = [str(f) for f in rng.permutation(FOOTPRINTS)]
    k = 0
    for r in roofs:
        if r in ("pyramid", "shed"):
            out.append((r, "rect"))
        else:
            out.append((r, fp_cycle[k % len(fp_cycle)]))
            k += 1
    return out


def build_scene(cfg: SynthConfig) -> Scene:
    """Generate the town for ``cfg`` (deterministic in ``cfg.seed``)."""
    import shapely

    rng = np.random.default_rng(cfg.seed)
    terrain = Terrain(cfg.terrain_slope, cfg.terrain_relief_m, ValueNoise(cfg.seed + 1),
                      cfg.terrain_terrace_m, cfg.terrain_terrace_width_m)
    ex, ey = cfg.extent_m
    xmin, ymin, xmax, ymax = -ex / 2, -ey / 2, ex / 2, ey / 2
    step = cfg.lot_size_m + cfg.road_width_m
    road_x = xmin + cfg.road_width_m / 2 + step * np.arange(cfg.lots_x + 1)
    road_y = ymin + cfg.road_width_m / 2 + step * np.arange(cfg.lots_y + 1)
    lots = [(xmin + cfg.road_width_m + cfg.lot_size_m / 2 + i * step,
             ymin + cfg.road_width_m + cfg.lot_size_m / 2 + j * step)
            for j in range(cfg.lots_y) for i in range(cfg.lots_x)]
    order = rng.permutation(len(lots))
    park_ids = set(order[: cfg.park_lots].tolist())
    building_lots = [k for k in range(len(lots)) if k not in park_ids]
    types = _assign_types(len(building_lots), rng)
    lot_half = cfg.lot_size_m / 2 - cfg.setback_m
    buildings: list[BuildingModel] = []
    footprints = []
    for n, (k, (roof, fp)) in enumerate(zip(building_lots, types)):
        spec = make_building(f"b{n + 1:04d}", lots[k], lot_half, roof, fp, terrain.z, rng,
                             chimney_p=cfg.chimney_fraction, dormer_p=cfg.dormer_fraction,
                             green_p=cfg.green_roof_fraction)
        model = union_solid(spec)
        buildings.append(model)
        footprints.append(shapely.union_all([shapely.Polygon(p.corners) for p in spec.wings]))

    # trees: in every lot; some placed so that the crown overhangs the roof
    trees: list[Tree] = []
    all_fp = shapely.union_all(footprints) if footprints else shapely.Polygon()
    for k, (cx, cy) in enumerate(lots):
        count = int(rng.poisson(cfg.trees_per_lot * (3 if k in park_ids else 1)))
        bidx = building_lots.index(k) if k in building_lots else None
        for _ in range(count):
            overhang = bidx is not None and rng.random() < cfg.overhang_fraction
            crown_r = rng.uniform(2.2, 3.6)
            for _attempt in range(40):
                x = rng.uniform(cx - cfg.lot_size_m / 2 + 1.0, cx + cfg.lot_size_m / 2 - 1.0)
                y = rng.uniform(cy - cfg.lot_size_m / 2 + 1.0, cy + cfg.lot_size_m / 2 - 1.0)
                pt = shapely.Point(x, y)
                dist = all_fp.distance(pt) if not all_fp.is_empty else 1e9
                if all_fp.contains(pt):
                    continue
                if overhang and 0.7 <= dist <= crown_r - 0.8:
                    break
                if not overhang and dist >= crown_r + 0.3:
                    break
            else:
                continue
            z0 = float(terrain.z(np.array([[x, y]]))[0])
            if overhang:
                eave = buildings[bidx].spec.base_z + buildings[bidx].spec.eave_m
                crown_z = max(eave + rng.uniform(0.5, 2.0), z0 + crown_r + 2.0)
            else:
                crown_z = z0 + crown_r + rng.uniform(1.5, 4.0)
            radii = np.array([crown_r, crown_r * rng.uniform(0.85, 1.15), crown_r * rng.uniform(0.8, 1.2)])
            center = np.array([x, y, crown_z])
            disc = shapely.Point(x, y).buffer(radii[:2].max())
            over = [buildings[i].spec.id for i, f in enumerate(footprints) if f.intersects(disc)]
            green = (rng.uniform(0.14, 0.24), rng.uniform(0.32, 0.46), rng.uniform(0.1, 0.18))
            trees.append(Tree(f"t{len(trees) + 1:04d}", np.array([x, y, z0]), float(rng.uniform(0.15, 0.3)),
                              float(crown_z - z0), center, radii, green, over))

    # cars: parked or driving along the roads, away from intersections
    cars: list[Car] = []
    palette = [(0.7, 0.1, 0.1), (0.1, 0.2, 0.6), (0.85, 0.85, 0.85), (0.1, 0.1, 0.1), (0.6, 0.6, 0.62),
               (0.9, 0.7, 0.1)]
    for axis, centres in ((0, road_x), (1, road_y)):
        for c in centres:
            for _ in range(int(rng.poisson(cfg.cars_per_road))):
                lot_i = int(rng.integers(cfg.lots_y if axis == 0 else cfg.lots_x))
                along = (ymin if axis == 0 else xmin) + cfg.road_width_m + lot_i * step \
                    + rng.uniform(3.0, cfg.lot_size_m - 3.0)
                lane = rng.choice([-1.0, 1.0]) * cfg.road_width_m / 4
                xy = np.array([c + lane, along]) if axis == 0 else np.array([along, c + lane])
                z0 = float(terrain.z(xy[None])[0])
                heading = (math.pi / 2 if axis == 0 else 0.0) + rng.normal(0, 0.03)
                cars.append(Car(f"c{len(cars) + 1:04d}", np.array([xy[0], xy[1], z0 + 0.72]), heading,
                                (4.3, 1.8, 1.45), palette[int(rng.integers(len(palette)))]))

    shrubs = _shrubs(cfg, lots, footprints, trees, terrain)

    margin = 1.6 * cfg.altitude_m + 10.0
    tv, tt = _grid_mesh(xmin - margin, ymin - margin, xmax + margin, ymax + margin, cfg.terrain_spacing_m, terrain.z)
    parts_v, parts_t, parts_s, parts_o = [tv], [tt], [np.full(len(tt), TERRAIN)], [np.full(len(tt), -1)]
    offset = len(tv)

    def add(v, t, sem, obj):
        nonlocal offset
        parts_v.append(v)
        parts_t.append(t + offset)
        parts_s.append(np.broadcast_to(sem, (len(t),)).copy())
        parts_o.append(np.full(len(t), obj))
        offset += len(v)

    for i, b in enumerate(buildings):
        sem = np.array([_SURFACE_TO_SEM[b.face_semantic[f]] for f in b.tri_face])
        add(b.vertices, b.triangles, sem, i)
    for i, tr in enumerate(trees):
        v, t = _cylinder(tr.base - [0, 0, 0.3], tr.trunk_radius_m, tr.trunk_height_m + 0.3)
        add(v, t, TRUNK, i)
        v, t = _ellipsoid(tr.crown_center, tr.crown_radii_m, rng)
        add(v, t, CROWN, i)
    for i, car in enumerate(cars):
        v, t = _box(car.center, car.size_m, car.heading_rad)
        add(v, t, CAR, i)
    shrub_rng = np.random.default_rng([cfg.seed, 44])     # their meshes' roughness: a stream of their own too
    for i, sh in enumerate(shrubs):
        v, t = _shrub_mesh(sh, shrub_rng)
        add(v, t, SHRUB, i)
    log.info("scene: %d buildings, %d trees, %d shrubs and hedges, %d cars, %d triangles", len(buildings), len(trees),
             len(shrubs), len(cars), sum(len(t) for t in parts_t))
    return Scene(cfg, terrain, (xmin, ymin, xmax, ymax), road_x, road_y, buildings, trees, cars, shrubs,
                 np.concatenate(parts_v), np.concatenate(parts_t).astype(np.int64),
                 np.concatenate(parts_s).astype(np.uint8), np.concatenate(parts_o).astype(np.int32), tv, tt)
