"""Sensors of the synthetic town: the UAV flight plan, airborne and terrestrial lidar."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from gsrecon.core.frames import intrinsics, look_at
from gsrecon.core.io.clouds import PointCloud
from gsrecon.core.runtime import progress
from gsrecon.synth.render import Renderer
from gsrecon.synth.scene import CAR, CROWN, ROOF, SHRUB, TERRAIN, TRUNK, WALL, Scene

# ASPRS LAS classes
UNCLASSIFIED, GROUND, LOW_VEG, MED_VEG, HIGH_VEG, BUILDING, LOW_NOISE, HIGH_NOISE = 1, 2, 3, 4, 5, 6, 7, 18


@dataclasses.dataclass
class CameraPose:
    name: str
    viewmat: np.ndarray   # world->camera 4x4, OpenCV
    center: np.ndarray    # true centre
    kind: str             # nadir | oblique


def camera_matrix(scene: Scene) -> np.ndarray:
    c = scene.cfg
    return intrinsics(c.focal_px, c.focal_px, c.image_width_px / 2, c.image_height_px / 2)


def flight_plan(scene: Scene) -> list[CameraPose]:
    """Lawnmower lines (north-south, alternating) of nadir views, then a ring of obliques.

    Spacing follows the overlaps: along-track baseline = (1 - forward) * footprint height,
    line spacing = (1 - side) * footprint width (image rows run along the track).
    """
    c = scene.cfg
    z = scene.mean_ground_z + c.altitude_m
    foot_w = c.altitude_m * c.image_width_px / c.focal_px
    foot_h = c.altitude_m * c.image_height_px / c.focal_px
    ex, ey = c.extent_m
    span_x, span_y = c.flight_coverage * ex, c.flight_coverage * ey
    n_lines = max(2, int(math.ceil(span_x / ((1 - c.side_overlap) * foot_w))) + 1)
    n_along = max(2, int(math.ceil(span_y / ((1 - c.forward_overlap) * foot_h))) + 1)
    xs = np.linspace(-span_x / 2, span_x / 2, n_lines)
    ys = np.linspace(-span_y / 2, span_y / 2, n_along)
    poses = []
    for li, x in enumerate(xs):
        heading = 1.0 if li % 2 == 0 else -1.0
        for y in (ys if heading > 0 else ys[::-1]):
            eye = np.array([x, y, z])
            vm = look_at(eye, eye - [0, 0, 1.0], up=(0.0, heading, 0.0))
            poses.append(CameraPose(f"img_{len(poses):04d}.jpg", vm, eye, "nadir"))
    tilt = math.radians(c.oblique_tilt_deg)
    r = 0.45 * max(ex, ey)
    for k in range(c.oblique_count):
        a = 2 * math.pi * k / max(c.oblique_count, 1) + math.pi / 4
        eye = np.array([r * math.cos(a), r * math.sin(a), z])
        inward = -eye[:2] / np.linalg.norm(eye[:2])
        d = np.array([inward[0] * math.sin(tilt), inward[1] * math.sin(tilt), -math.cos(tilt)])
        vm = look_at(eye, eye + d, up=(0.0, 0.0, 1.0))
        poses.append(CameraPose(f"img_{len(poses):04d}.jpg", vm, eye, "oblique"))
    return poses


def _classify(scene: Scene, tri: np.ndarray, points: np.ndarray) -> np.ndarray:
    sem = scene.tri_semantic[tri]
    cls = np.full(len(tri), UNCLASSIFIED, dtype=np.uint8)
    cls[sem == TERRAIN] = GROUND
    cls[np.isin(sem, [ROOF, WALL])] = BUILDING
    veg = np.isin(sem, [CROWN, TRUNK, SHRUB])
    if veg.any():
        hag = points[veg, 2] - scene.terrain.z(points[veg, :2])
        cls[veg] = np.where(hag < 0.5, LOW_VEG, np.where(hag < 2.0, MED_VEG, HIGH_VEG))
    cls[sem == CAR] = UNCLASSIFIED
    return cls


def simulate_als(scene: Scene, renderer: Renderer, rng: np.random.Generator) -> PointCloud:
    """Airborne lidar: north-south strips, scan angle up to ``als_max_scan_deg``, range noise,
    first + last returns through tree crowns, and a few isolated low/high outliers.

    A crown is a volume of leaves, not the surface of its mesh: a pulse's first return comes from up to
    ``als_crown_depth_m`` inside it (uniformly), which makes crowns as rough at the scale of a few points
    as real ones (swissSURFACE3D: 0.17 m median roughness of 16 neighbours, roofs 0.04 m). The depth draws
    from a stream of its own, so the town's other points are those of a cloud without it."""
    c = scene.cfg
    xmin, ymin, xmax, ymax = scene.bounds
    spacing = 1.0 / math.sqrt(c.als_density_per_m2)
    gx = np.arange(xmin, xmax, spacing)
    gy = np.arange(ymin, ymax, spacing)
    X, Y = np.meshgrid(gx, gy)
    targets = np.column_stack([X.ravel(), Y.ravel()]) + rng.uniform(-0.5, 0.5, (X.size, 2)) * spacing
    H = scene.mean_ground_z + c.als_altitude_m
    line_spacing = c.als_altitude_m * math.tan(math.radians(c.als_max_scan_deg))
    lines = np.arange(xmin, xmax + line_spacing, line_spacing)
    lx = lines[np.argmin(np.abs(targets[:, :1] - lines[None]), axis=1)]
    origins = np.column_stack([lx, targets[:, 1], np.full(len(targets), H)])
    ground = np.column_stack([targets, scene.terrain.z(targets)])
    dirs = ground - origins
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    hits = renderer.cast(origins, dirs)
    v = hits.valid
    pts = hits.points[v] + dirs[v] * rng.normal(0, c.als_range_noise_m, (v.sum(), 1))
    tri = hits.tri[v]
    nrm = hits.normals[v]
    n_ret = np.ones(len(pts), dtype=np.uint8)
    ret = np.ones(len(pts), dtype=np.uint8)
    # pulses on crowns: some energy reaches what is below (last return from the scene without trees)
    on_crown = scene.tri_semantic[tri] == CROWN
    # the leaf depth draws from a stream of its own: the other draws stay as they were
    crown_rng = np.random.default_rng([c.seed, 29])
    pts[on_crown] += dirs[v][on_crown] * crown_rng.uniform(0.0, c.als_crown_depth_m, (int(on_crown.sum()), 1))
    through = on_crown & (rng.random(len(pts)) < c.als_penetration)
    extra_pts = np.zeros((0, 3))
    extra_tri = np.zeros(0, dtype=np.int64)
    extra_nrm = np.zeros((0, 3))
    if through.any():
        no_trees = Renderer(scene, exclude_trees=True)
        o2, d2 = origins[v][through], dirs[v][through]
        h2 = no_trees.cast(o2, d2)
        ok = h2.valid
        extra_pts = h2.points[ok] + d2[ok] * rng.normal(0, c.als_range_noise_m, (ok.sum(), 1))
        extra_tri = h2.tri[ok]
        extra_nrm = h2.normals[ok]
        idx = np.nonzero(through)[0][ok]
        n_ret[idx] = 2
    all_pts = np.concatenate([pts, extra_pts])
    all_tri = np.concatenate([tri, extra_tri])
    ret = np.concatenate([ret, np.full(len(extra_pts), 2, dtype=np.uint8)])
    n_ret = np.concatenate([n_ret, np.full(len(extra_pts), 2, dtype=np.uint8)])
    normals = np.concatenate([nrm, extra_nrm])
    rgb = renderer.shade(all_pts, normals, all_tri)
    cls = _classify(scene, all_tri, all_pts)
    intensity = (renderer.albedo(all_pts, normals, all_tri).mean(axis=1) * 60000).astype(np.uint16)
    # isolated outliers: multipath below ground (class 7) and birds/haze above (class 18)
    n_noise = int(round(c.als_noise_fraction * len(all_pts)))
    if n_noise:
        pick = rng.integers(0, len(targets), n_noise)
        low = rng.random(n_noise) < 0.5
        zg = ground[pick, 2]
        nz = np.where(low, zg - rng.uniform(1.0, 5.0, n_noise), zg + rng.uniform(15.0, 60.0, n_noise))
        noise_pts = np.column_stack([targets[pick], nz])
        all_pts = np.concatenate([all_pts, noise_pts])
        cls = np.concatenate([cls, np.where(low, LOW_NOISE, HIGH_NOISE).astype(np.uint8)])
        rgb = np.concatenate([rgb, np.full((n_noise, 3), 0.5)])
        intensity = np.concatenate([intensity, np.full(n_noise, 500, dtype=np.uint16)])
        ret = np.concatenate([ret, np.ones(n_noise, dtype=np.uint8)])
        n_ret = np.concatenate([n_ret, np.ones(n_noise, dtype=np.uint8)])
    return PointCloud(all_pts, {
        "classification": cls,
        "rgb": np.clip(np.round(255 * rgb ** (1 / 1.4)), 0, 255).astype(np.uint8),
        "intensity": intensity,
        "return_number": ret,
        "number_of_returns": n_ret,
    })


def tls_stations(scene: Scene) -> np.ndarray:
    """Scanner positions: the middle of every road segment (where a surveyor scans two facades)."""
    c = scene.cfg
    pts = []
    mids_y = (scene.road_y[:-1] + scene.road_y[1:]) / 2
    mids_x = (scene.road_x[:-1] + scene.road_x[1:]) / 2
    pts += [(x, y) for x in scene.road_x for y in mids_y]
    pts += [(x, y) for x in mids_x for y in scene.road_y]
    xy = np.asarray(pts, dtype=np.float64)
    z = scene.terrain.z(xy) + c.tls_height_m
    return np.column_stack([xy, z])


def simulate_tls(scene: Scene, renderer: Renderer, rng: np.random.Generator) -> PointCloud:
    """Terrestrial scans from ground stations: dense facades, little or no roof."""
    c = scene.cfg
    step = math.radians(c.tls_angular_step_deg)
    az = np.arange(0, 2 * math.pi, step)
    el = np.arange(math.radians(-40), math.radians(75), step)
    A, E = np.meshgrid(az, el)
    dirs = np.column_stack([np.cos(E.ravel()) * np.sin(A.ravel()), np.cos(E.ravel()) * np.cos(A.ravel()),
                            np.sin(E.ravel())])
    out_pts, out_tri, out_nrm, out_station = [], [], [], []
    for si, s in enumerate(progress(tls_stations(scene), desc="terrestrial scans", unit="station")):
        o = np.broadcast_to(s, dirs.shape).copy()
        h = renderer.cast(o, dirs)
        keep = h.valid & (h.t <= c.tls_max_range_m) & (h.t > 0.5)
        # range noise grows slightly at grazing incidence
        cosi = np.abs(np.einsum("ij,ij->i", h.normals[keep], dirs[keep]))
        sigma = c.tls_range_noise_m * (1.0 + 0.5 / np.maximum(cosi, 0.2))
        p = h.points[keep] + dirs[keep] * (rng.normal(0, 1, keep.sum()) * sigma)[:, None]
        out_pts.append(p)
        out_tri.append(h.tri[keep])
        out_nrm.append(h.normals[keep])
        out_station.append(np.full(keep.sum(), si, dtype=np.uint16))
    pts = np.concatenate(out_pts)
    tri = np.concatenate(out_tri)
    rgb = renderer.shade(pts, np.concatenate(out_nrm), tri)
    return PointCloud(pts, {"rgb": np.clip(np.round(255 * rgb ** (1 / 1.4)), 0, 255).astype(np.uint8),
                            "station": np.concatenate(out_station)})
