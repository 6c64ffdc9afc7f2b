"""Ray casting of the synthetic town (Open3D ``RaycastingScene``) with procedural textures
and Lambertian shading under a sun with cast shadows.

Colour is a function of the surface point only (view-independent), so the photographs,
the true orthophoto and the lidar colours of one point agree — as they would for a
Lambertian world. Textures are multi-scale (0.1-10 m) so SIFT finds stable features at
the image GSD.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from gsrecon.core.frames import pixel_rays
from gsrecon.synth.noise import ValueNoise
from gsrecon.synth.scene import BUILDING_GROUND, CAR, CROWN, ROOF, SHRUB, TERRAIN, TRUNK, WALL, Scene

SKY = np.array([0.68, 0.78, 0.92])
AMBIENT, DIFFUSE = 0.38, 0.72


def sun_direction(azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    """Unit vector towards the sun; azimuth clockwise from north (+y)."""
    az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
    return np.array([math.sin(az) * math.cos(el), math.cos(az) * math.cos(el), math.sin(el)])


@dataclasses.dataclass
class Hits:
    """First hits of a batch of rays; ``valid`` is False where a ray left the scene."""

    t: np.ndarray          # [N]
    tri: np.ndarray        # [N] triangle index (undefined where not valid)
    points: np.ndarray     # [N, 3]
    normals: np.ndarray    # [N, 3] geometric normals, facing the ray origin
    valid: np.ndarray      # [N] bool


class Renderer:
    """Ray casting, texturing and shading of one :class:`Scene`."""

    def __init__(self, scene: Scene, *, exclude_trees: bool = False):
        import open3d as o3d

        self.scene = scene
        self.normals = scene.tri_normals
        tris = scene.triangles
        self._tri_map = np.arange(len(tris))
        if exclude_trees:
            keep = ~np.isin(scene.tri_semantic, [CROWN, TRUNK])
            self._tri_map = np.nonzero(keep)[0]
            tris = tris[keep]
        self._rc = o3d.t.geometry.RaycastingScene()
        mesh = o3d.t.geometry.TriangleMesh()
        mesh.vertex.positions = o3d.core.Tensor(scene.vertices.astype(np.float32))
        mesh.triangle.indices = o3d.core.Tensor(tris.astype(np.int32))
        self._rc.add_triangles(mesh)
        self.noise = ValueNoise(scene.cfg.seed + 7)
        self.sun = sun_direction(scene.cfg.sun_azimuth_deg, scene.cfg.sun_elevation_deg)
        b = scene.buildings
        self._facade = np.array([m.spec.facade_rgb for m in b]).reshape(-1, 3)
        self._roof = np.array([m.spec.roof_rgb for m in b]).reshape(-1, 3)
        self._roofmat = np.array([{"tiles": 0, "flat": 1, "green": 2}[m.spec.roof_material] for m in b])
        self._base = np.array([m.spec.base_z for m in b])
        self._tree_rgb = np.array([t.rgb for t in scene.trees]).reshape(-1, 3)
        self._car_rgb = np.array([c.rgb for c in scene.cars]).reshape(-1, 3)
        self._shrub_rgb = np.array([sh.rgb for sh in scene.shrubs]).reshape(-1, 3)
        self._car_z = np.array([c.center[2] for c in scene.cars])

    # ---- geometry -------------------------------------------------------------------
    def cast(self, origins: np.ndarray, dirs: np.ndarray, chunk: int = 1 << 20) -> Hits:
        import open3d as o3d

        n = len(origins)
        t = np.empty(n)
        tri = np.empty(n, dtype=np.int64)
        for s in range(0, n, chunk):
            rays = np.concatenate([origins[s:s + chunk], dirs[s:s + chunk]], axis=1).astype(np.float32)
            ans = self._rc.cast_rays(o3d.core.Tensor(rays))
            t[s:s + chunk] = ans["t_hit"].numpy()
            tri[s:s + chunk] = ans["primitive_ids"].numpy().astype(np.int64)
        valid = np.isfinite(t)
        tri = np.where(valid, self._tri_map[np.where(valid, tri, 0)], -1)
        pts = origins + dirs * np.where(valid, t, 0.0)[:, None]
        nrm = self.normals[np.maximum(tri, 0)]
        flip = np.einsum("ij,ij->i", nrm, dirs) > 0
        nrm = np.where(flip[:, None], -nrm, nrm)
        return Hits(t, tri, pts, nrm, valid)

    def in_shadow(self, points: np.ndarray, normals: np.ndarray) -> np.ndarray:
        origins = points + normals * 0.03
        dirs = np.broadcast_to(self.sun, points.shape)
        h = self.cast(origins, np.ascontiguousarray(dirs))
        return h.valid

    # ---- appearance -----------------------------------------------------------------
    def albedo(self, points: np.ndarray, normals: np.ndarray, tri: np.ndarray) -> np.ndarray:
        """Surface colour (linear RGB in [0, 1]) of hits on triangles ``tri``."""
        sc = self.scene
        sem = sc.tri_semantic[tri]
        obj = sc.tri_object[tri]
        out = np.zeros((len(points), 3))
        fbm = self.noise.fbm
        for code in np.unique(sem):
            m = sem == code
            p, n, o = points[m], normals[m], obj[m]
            if code == TERRAIN:
                out[m] = self._terrain(p)
            elif code == WALL:
                out[m] = self._wall(p, n, o)
            elif code == ROOF:
                out[m] = self._roof_colour(p, n, o, tri[m])
            elif code == CROWN:
                v = fbm(p, 1.6, octaves=4)
                leaf = 0.55 + 0.9 * v
                out[m] = self._tree_rgb[o] * leaf[:, None]
            elif code == SHRUB:
                out[m] = self._shrub_rgb[o] * (0.55 + 0.9 * fbm(p, 2.5, octaves=4))[:, None]
            elif code == TRUNK:
                out[m] = np.array([0.32, 0.22, 0.14]) * (0.8 + 0.4 * fbm(p, 3.0, 2))[:, None]
            elif code == CAR:
                body = self._car_rgb[o]
                glass = (p[:, 2] - self._car_z[o]) > 0.15
                c = np.where(glass[:, None], np.array([0.08, 0.1, 0.12]), body)
                out[m] = c * (0.85 + 0.3 * fbm(p, 2.0, 2))[:, None]
            elif code == BUILDING_GROUND:
                out[m] = 0.2
        return np.clip(out, 0.0, 1.0)

    def _terrain(self, p):
        sc, cfg = self.scene, self.scene.cfg
        fbm = self.noise.fbm
        x, y = p[:, 0], p[:, 1]
        half = cfg.road_width_m / 2
        dx = np.abs(x[:, None] - sc.road_x[None]).min(axis=1)
        dy = np.abs(y[:, None] - sc.road_y[None]).min(axis=1)
        xmin, ymin, xmax, ymax = sc.bounds
        inside = (x > xmin - 1) & (x < xmax + 1) & (y > ymin - 1) & (y < ymax + 1)
        on_road = inside & ((dx < half) | (dy < half))
        walk = inside & ~on_road & ((dx < half + 1.5) | (dy < half + 1.5))
        v1 = fbm(p, 0.35, octaves=5)
        v2 = fbm(p, 2.5, octaves=3)
        grass = np.array([0.3, 0.47, 0.2]) * (0.55 + 0.5 * v1 + 0.35 * v2)[:, None]
        # fields outside the town: strips of different crops
        strip = np.floor((x + 0.37 * y) / 14.0)
        tint = 0.85 + 0.3 * np.abs(np.sin(strip * 1.7))
        grass = np.where(inside[:, None], grass, grass * np.stack([tint, np.ones_like(tint), 0.9 * tint], 1))
        asphalt = (0.26 + 0.12 * v1 + 0.12 * v2)[:, None] * np.ones(3)
        # dashed centre lines
        along = np.where(dx < half, y, x)
        across = np.minimum(np.where(dx < half, dx, 99), np.where(dy < half, dy, 99))
        dash = (across < 0.09) & (np.mod(along, 6.0) < 3.0) & ~((dx < half) & (dy < half))
        asphalt = np.where(dash[:, None], 0.85, asphalt)
        tiles = (np.abs(np.sin(math.pi * x / 0.6)) < 0.12) | (np.abs(np.sin(math.pi * y / 0.6)) < 0.12)
        pave = (0.58 + 0.15 * v2 - 0.15 * tiles)[:, None] * np.array([1.0, 0.97, 0.92])
        out = np.where(on_road[:, None], asphalt, np.where(walk[:, None], pave, grass))
        return out

    def _wall(self, p, n, o):
        fbm = self.noise.fbm
        h = np.linalg.norm(n[:, :2], axis=1, keepdims=True)
        t = np.column_stack([-n[:, 1], n[:, 0]]) / np.maximum(h, 1e-9)
        u = np.einsum("ij,ij->i", p[:, :2], t)
        v = p[:, 2] - self._base[o]
        fu, fv = np.mod(u / 2.6, 1.0), np.mod((v - 0.6) / 3.0, 1.0)
        win = (fu > 0.3) & (fu < 0.72) & (fv > 0.25) & (fv < 0.7) & (v > 1.0)
        frame = (fu > 0.27) & (fu < 0.75) & (fv > 0.22) & (fv < 0.73) & (v > 1.0) & ~win
        # each part's noise only at its own points (the noise is pointwise)
        out = np.full((len(p), 3), 0.95)                                                    # frames
        m = ~win & ~frame
        out[m] = self._facade[o[m]] * (0.8 + 0.25 * fbm(p[m], 0.8, 4) + 0.1 * fbm(p[m], 6.0, 2))[:, None]  # plaster
        out[win] = np.array([0.12, 0.16, 0.22]) * (0.7 + 0.8 * fbm(p[win], 1.5, 2))[:, None]  # glass
        return out

    def _roof_colour(self, p, n, o, tri):
        fbm = self.noise.fbm
        mat = self._roofmat[o]
        base = self._roof[o]
        g = n[:, :2]
        gn = np.linalg.norm(g, axis=1, keepdims=True)
        down = np.where(gn > 1e-6, g / np.maximum(gn, 1e-9), np.array([1.0, 0.0]))
        s = np.einsum("ij,ij->i", p[:, :2], down)
        t = p[:, 0] * -down[:, 1] + p[:, 1] * down[:, 0]
        rows = 0.78 + 0.22 * np.abs(np.sin(math.pi * s / 0.38))
        stagger = np.where(np.mod(np.floor(s / 0.38), 2) == 0, 0.0, 0.15)
        cols = 0.9 + 0.1 * (np.mod(t / 0.3 + stagger, 1.0) > 0.1)
        # each material's noise only at its own points (the noise is pointwise: the same values as over all)
        shade = np.empty(len(p))
        m = mat == 0
        shade[m] = rows[m] * cols[m] * (0.7 + 0.45 * fbm(p[m], 0.45, 4) + 0.15 * fbm(p[m], 3.0, 2))
        m = mat == 1
        shade[m] = 0.65 + 0.5 * fbm(p[m], 0.6, 5)
        m = mat == 2
        shade[m] = 0.55 + 0.5 * fbm(p[m], 0.35, 5) + 0.35 * fbm(p[m], 2.5, 3)
        # chimneys and dormer cheeks keep the roof material; chimney tops are dark
        return base * shade[:, None]

    def shade(self, points, normals, tri, *, shadows: bool = True) -> np.ndarray:
        alb = self.albedo(points, normals, tri)
        lam = np.clip(normals @ self.sun, 0.0, None)
        if shadows and len(points):
            lam = np.where(self.in_shadow(points, normals), 0.0, lam)
        return alb * (AMBIENT + DIFFUSE * lam)[:, None]

    # ---- products -------------------------------------------------------------------
    def render_image(self, viewmat, K, width: int, height: int, supersample: int = 1,
                     rng: np.random.Generator | None = None, noise_levels: float = 0.0) -> np.ndarray:
        """RGB uint8 [H, W, 3] seen by a pinhole camera (``supersample`` x ``supersample`` per pixel)."""
        s = int(supersample)
        origins, dirs = pixel_rays(viewmat, K, width, height, s)
        o = np.ascontiguousarray(origins.reshape(-1, 3))
        d = np.ascontiguousarray(dirs.reshape(-1, 3))
        h = self.cast(o, d)
        col = np.tile(SKY, (len(o), 1))
        if h.valid.any():
            col[h.valid] = self.shade(h.points[h.valid], h.normals[h.valid], h.tri[h.valid])
        img = col.reshape(height, s, width, s, 3).mean(axis=(1, 3))
        img = 255.0 * np.clip(img, 0, 1) ** (1 / 1.4)
        if rng is not None and noise_levels > 0:
            img = img + rng.normal(0.0, noise_levels, img.shape)
        return np.clip(np.round(img), 0, 255).astype(np.uint8)

    def render_ortho(self, grid, z_top: float):
        """True orthophoto (uint8 RGB), DSM (float32, m) and first-hit semantic codes on ``grid``."""
        X, Y = grid.centres()
        o = np.column_stack([X.ravel(), Y.ravel(), np.full(X.size, z_top)])
        d = np.tile([0.0, 0.0, -1.0], (len(o), 1))
        h = self.cast(o, d)
        col = np.tile(SKY, (len(o), 1))
        col[h.valid] = self.shade(h.points[h.valid], h.normals[h.valid], h.tri[h.valid])
        img = np.clip(np.round(255.0 * np.clip(col, 0, 1) ** (1 / 1.4)), 0, 255).astype(np.uint8)
        dsm = np.where(h.valid, h.points[:, 2], np.nan).astype(np.float32)
        sem = np.where(h.valid, self.scene.tri_semantic[np.maximum(h.tri, 0)], 0).astype(np.uint8)
        shape = (grid.height, grid.width)
        return img.reshape(*shape, 3), dsm.reshape(shape), sem.reshape(shape)
