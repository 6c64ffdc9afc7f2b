"""Ground truth of the synthetic town: CityJSON LoD2.2 buildings, roof planes, trees,
terrain, and dense samples of the surfaces the cameras see."""

from __future__ import annotations

import numpy as np

from gsrecon.core.frames import project
from gsrecon.core.io.clouds import PointCloud
from gsrecon.core.io.gcps import ControlPoint
from gsrecon.core.runtime import progress
from gsrecon.synth.render import Renderer
from gsrecon.synth.scene import BUILDING_GROUND, TERRAIN, Scene
from gsrecon.synth.sensors import CameraPose


def building_attributes(model) -> dict:
    s = model.spec
    top = float(model.vertices[:, 2].max())
    n_roof = sum(1 for sem, part in zip(model.face_semantic, model.face_part) if sem == "RoofSurface" and part == "roof")
    return {"roofType": s.roof_type, "footprintShape": s.footprint, "measuredHeight": round(top - s.base_z, 3),
            "eaveHeight": round(s.eave_m, 3), "baseElevation": round(s.base_z, 3),
            "roofMaterial": s.roof_material, "greenRoof": s.roof_material == "green", "roofPlanes": n_roof}


def roof_planes(scene: Scene) -> list[dict]:
    """Every roof face of every building in the ``planes.json`` format."""
    out = []
    for b in scene.buildings:
        for fi, (sem, part) in enumerate(zip(b.face_semantic, b.face_part)):
            if sem != "RoofSurface":
                continue
            n, d = b.face_plane[fi]
            rings = b.faces[fi]
            out.append({
                "building_id": b.spec.id,
                "normal": [float(x) for x in n],
                "d": float(d),
                "polygon": [[float(x) for x in b.vertices[i]] for i in rings[0]],
                "holes": [[[float(x) for x in b.vertices[i]] for i in r] for r in rings[1:]],
                "area_m2": round(float(b.face_area[fi]), 4),
                "part": part,
                "slope_deg": round(float(np.degrees(np.arccos(np.clip(n[2], -1, 1)))), 3),
            })
    return out


def trees_json(scene: Scene) -> list[dict]:
    return [{"id": t.id, "trunk_base": t.base.tolist(), "trunk_radius_m": t.trunk_radius_m,
             "trunk_height_m": t.trunk_height_m, "crown_center": t.crown_center.tolist(),
             "crown_radii_m": t.crown_radii_m.tolist(), "overhangs": t.overhangs} for t in scene.trees]


def shrubs_json(scene: Scene) -> list[dict]:
    return [{"id": sh.id, "kind": sh.kind, "base": sh.base.tolist(), "size_m": list(sh.size_m),
             "heading_rad": sh.heading_rad} for sh in scene.shrubs]


def sample_surfaces(scene: Scene, spacing_m: float, rng: np.random.Generator, margin_m: float = 2.0):
    """Area-uniform samples (about 1 per ``spacing_m``^2) on every visible-kind surface of the town
    (terrain within the town bounds + ``margin_m``; building bottoms excluded)."""
    v, t = scene.vertices, scene.triangles
    keep = scene.tri_semantic != BUILDING_GROUND
    cent = v[t].mean(axis=1)
    xmin, ymin, xmax, ymax = scene.bounds
    in_town = (cent[:, 0] > xmin - margin_m) & (cent[:, 0] < xmax + margin_m) & \
              (cent[:, 1] > ymin - margin_m) & (cent[:, 1] < ymax + margin_m)
    keep &= (scene.tri_semantic != TERRAIN) | in_town
    idx = np.nonzero(keep)[0]
    a, b, c = v[t[idx, 0]], v[t[idx, 1]], v[t[idx, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    counts = rng.poisson(area / spacing_m**2)
    tri = np.repeat(idx, counts)
    r1 = np.sqrt(rng.random(len(tri)))
    r2 = rng.random(len(tri))
    A, B, C = v[t[tri, 0]], v[t[tri, 1]], v[t[tri, 2]]
    pts = (1 - r1)[:, None] * A + (r1 * (1 - r2))[:, None] * B + (r1 * r2)[:, None] * C
    return pts, tri


def visible_in(renderer: Renderer, points: np.ndarray, normals: np.ndarray, pose: CameraPose, K: np.ndarray,
               width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """(indices, pixels) of the points one camera sees: inside the frame, in front, front face, not occluded."""
    uv, z = project(points, pose.viewmat, K)
    inside = (z > 0.1) & (uv[:, 0] >= 0) & (uv[:, 0] < width) & (uv[:, 1] >= 0) & (uv[:, 1] < height)
    to_cam = pose.center - points
    dist = np.linalg.norm(to_cam, axis=1)
    facing = np.einsum("ij,ij->i", normals, to_cam) > 0
    cand = np.nonzero(inside & facing)[0]
    if len(cand) == 0:
        return cand, uv[cand]
    dirs = -to_cam[cand] / dist[cand, None]
    origins = np.broadcast_to(pose.center, dirs.shape).copy()
    h = renderer.cast(origins, dirs)
    tol = np.maximum(0.02, 0.002 * dist[cand])
    seen = cand[h.valid & (h.t >= dist[cand] - tol)]
    return seen, uv[seen]


def count_views(renderer: Renderer, points: np.ndarray, normals: np.ndarray, poses: list[CameraPose],
                K: np.ndarray, width: int, height: int) -> np.ndarray:
    """How many cameras see each point (:func:`visible_in`)."""
    counts = np.zeros(len(points), dtype=np.uint16)
    for pose in progress(poses, desc="surface visibility", unit="view"):
        counts[visible_in(renderer, points, normals, pose, K, width, height)[0]] += 1
    return counts


def control_points(scene: Scene, renderer: Renderer, poses: list[CameraPose], K: np.ndarray,
                   rng: np.random.Generator) -> tuple[list[dict], list]:
    """Surveyed ground targets at road crossings (open ground; the cars keep away from them), as a survey
    crew would lay them out: the crossing nearest the centre, then each next the farthest from those
    chosen, up to ``gcp_count``, among crossings at least 3 cameras see.

    Returns (truth: name and exact position of each, the survey as written to ``gcp_list.txt``:
    :class:`~gsrecon.core.io.gcps.ControlPoint` with the surveyed position (``gcp_sigma_m`` noise) and
    every image that sees the target, marked at its projection plus ``gcp_click_sigma_px`` noise).
    The targets are not painted into the photographs: the marks stand for an operator's clicks."""
    cfg = scene.cfg
    if cfg.gcp_count == 0:
        return [], []
    xy = np.array([(x, y) for y in scene.road_y for x in scene.road_x], dtype=np.float64)
    pts = np.column_stack([xy, scene.terrain.z(xy)])
    up = np.tile([0.0, 0.0, 1.0], (len(pts), 1))
    seen = [visible_in(renderer, pts, up, pose, K, cfg.image_width_px, cfg.image_height_px) for pose in poses]
    views = np.zeros(len(pts), dtype=int)
    for idx, _ in seen:
        views[idx] += 1
    cand = np.flatnonzero(views >= 3)
    if len(cand) == 0:
        return [], []
    centre = pts[cand, :2].mean(axis=0)
    chosen = [int(cand[np.argmin(np.linalg.norm(pts[cand, :2] - centre, axis=1))])]
    while len(chosen) < min(cfg.gcp_count, len(cand)):
        d = np.min(np.linalg.norm(pts[cand, None, :2] - pts[None, chosen, :2], axis=-1), axis=1)
        chosen.append(int(cand[np.argmax(d)]))
    sigma = np.array([cfg.gcp_sigma_m, cfg.gcp_sigma_m, cfg.gcp_sigma_z_m])
    truth, survey = [], []
    for k, i in enumerate(chosen):
        name = f"gcp{k + 1:02d}"
        truth.append({"name": name, "xyz": pts[i].tolist(), "views": int(views[i])})
        cp = ControlPoint(name, pts[i] + rng.normal(0, sigma))
        for pose, (idx, uv) in zip(poses, seen):
            hit = np.flatnonzero(idx == i)
            if len(hit):
                u, v = uv[hit[0]] + rng.normal(0, cfg.gcp_click_sigma_px, 2)
                cp.observations.append((pose.name, float(u), float(v)))
        survey.append(cp)
    return truth, survey


def surface_samples(scene: Scene, renderer: Renderer) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The town's ground-truth surface samples (:func:`sample_surfaces` at ``surface_spacing_m``, the seed's
    own draws): points, triangles, normals. The same in every process."""
    pts, tri = sample_surfaces(scene, scene.cfg.surface_spacing_m, np.random.default_rng([scene.cfg.seed, 4]))
    return pts, tri, renderer.normals[tri]


def surface_cloud(scene: Scene, renderer: Renderer, poses, K, *, samples=None,
                  views: np.ndarray | None = None) -> PointCloud:
    """:func:`surface_samples` (or ``samples``, what it returned) with their semantics and ``n_views``:
    ``views`` when the caller counted them (the photographs' workers do,
    :func:`gsrecon.synth.generate.synthesize`), else :func:`count_views`."""
    cfg = scene.cfg
    pts, tri, nrm = surface_samples(scene, renderer) if samples is None else samples
    if views is None:
        views = count_views(renderer, pts, nrm, poses, K, cfg.image_width_px, cfg.image_height_px)
    return PointCloud(pts, {"normals": nrm.astype(np.float32), "semantic": scene.tri_semantic[tri],
                            "object": scene.tri_object[tri], "n_views": views})
