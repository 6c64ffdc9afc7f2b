"""Surface meshes from clouds: Poisson reconstruction (Open3D) with low-density trimming, or
ball pivoting; cleaned of duplicates, degenerate faces and small components.

Poisson takes one point per cell of half its octree's finest cell (``sample_m``; the cloud's longest side
/ 2**depth / 2): points closer than that add nothing to a surface of that resolution, and the normals'
consistent orientation (a minimum spanning tree over the k-nearest-neighbour graph) costs in proportion to
the points. The normals are estimated on every point first, and oriented by a spanning tree over their
neighbours (:mod:`gsrecon.fusion.orient`)."""

from __future__ import annotations

import dataclasses
from typing import Literal

import numpy as np

from gsrecon.core.cells import cell_keys, one_per_cell
from gsrecon.core.errors import InputDataError
from gsrecon.core.runtime import num_threads
from gsrecon.fusion.orient import orient_normals


@dataclasses.dataclass(frozen=True)
class MeshConfig:
    method: Literal["poisson", "ball_pivoting"] = "poisson"
    poisson_depth: int = 9
    density_quantile: float = 0.05     # Poisson vertices below this density quantile are removed
    normal_radius_m: float = 0.3
    orient_k: int = 15
    orient: Literal["scipy", "open3d"] = "scipy"  # the normals' consistent orientation (gsrecon.fusion.orient),
                                                # or Open3D's, the reference (one thread; 6x slower on the demo)
    ball_radii_m: tuple[float, ...] = (0.1, 0.2, 0.4)
    min_component_triangles: int = 100
    trim_distance_m: float = 0.5       # drop Poisson faces farther than this from any input point
    sample_m: float | None = None      # Poisson: one point per cell of this size; None: half the octree's finest
                                       # cell; 0: every point


@dataclasses.dataclass
class MeshResult:
    vertices: np.ndarray
    triangles: np.ndarray

    def to_trimesh(self):
        import trimesh

        return trimesh.Trimesh(self.vertices, self.triangles, process=False)


def mesh_cloud(xyz: np.ndarray, cfg: MeshConfig = MeshConfig(), normals: np.ndarray | None = None) -> MeshResult:
    import open3d as o3d

    xyz = np.asarray(xyz, dtype=np.float64)
    if len(xyz) < 20:
        raise InputDataError(f"meshing needs at least 20 points, got {len(xyz)}")
    if not np.isfinite(xyz).all():
        raise InputDataError("cloud contains NaN or inf coordinates")
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    if normals is None:
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=cfg.normal_radius_m, max_nn=30))
    else:
        pcd.normals = o3d.utility.Vector3dVector(np.asarray(normals, dtype=np.float64))
    if cfg.method == "poisson":
        pcd = pcd.select_by_index(poisson_sample(xyz, cfg))
    if normals is None:
        if cfg.orient == "scipy":
            pcd.normals = o3d.utility.Vector3dVector(orient_normals(np.asarray(pcd.points), np.asarray(pcd.normals),
                                                                    cfg.orient_k))
        else:
            pcd.orient_normals_consistent_tangent_plane(cfg.orient_k)
            # building scenes: most surfaces face up or outwards; make the majority face up
            n = np.asarray(pcd.normals)
            if (n[:, 2] < 0).mean() > 0.5:
                pcd.normals = o3d.utility.Vector3dVector(-n)
    if cfg.method == "poisson":
        mesh, dens = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pcd, depth=cfg.poisson_depth)
        dens = np.asarray(dens)
        mesh.remove_vertices_by_mask(dens < np.quantile(dens, cfg.density_quantile))
        if cfg.trim_distance_m > 0:
            from scipy.spatial import cKDTree

            v = np.asarray(mesh.vertices)
            d, _ = cKDTree(xyz).query(v, workers=num_threads())
            mesh.remove_vertices_by_mask(d > cfg.trim_distance_m)
    else:
        mesh = o3d.geometry.TriangleMesh.create_from_point_cloud_ball_pivoting(
            pcd, o3d.utility.DoubleVector(list(cfg.ball_radii_m)))
    mesh.remove_duplicated_vertices()
    mesh.remove_duplicated_triangles()
    mesh.remove_degenerate_triangles()
    mesh.remove_non_manifold_edges()
    if cfg.min_component_triangles > 0 and len(mesh.triangles):
        labels, counts, _ = mesh.cluster_connected_triangles()
        labels, counts = np.asarray(labels), np.asarray(counts)
        mesh.remove_triangles_by_mask(counts[labels] < cfg.min_component_triangles)
        mesh.remove_unreferenced_vertices()
    if len(mesh.triangles) == 0:
        raise InputDataError("meshing produced no triangles (too few or too scattered points)")
    return MeshResult(np.asarray(mesh.vertices).copy(), np.asarray(mesh.triangles).copy())


def poisson_sample(xyz: np.ndarray, cfg: MeshConfig) -> np.ndarray:
    """Indices of the points Poisson meshes: the first of each cell of ``cfg.sample_m`` (None: half the
    finest octree cell of ``cfg.poisson_depth`` over the cloud's longest side; 0: every point)."""
    size = cfg.sample_m
    if size is None:
        size = float(np.ptp(xyz, axis=0).max()) / 2 ** cfg.poisson_depth / 2
    if size <= 0:
        return np.arange(len(xyz))
    return one_per_cell(cell_keys(xyz, size))


def sample_mesh(m: MeshResult, spacing_m: float, seed: int = 0) -> np.ndarray:
    """Area-uniform points on the mesh, about one per spacing_m^2."""
    v, t = m.vertices, m.triangles
    a, b, c = v[t[:, 0]], v[t[:, 1]], v[t[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    rng = np.random.default_rng(seed)
    n = rng.poisson(area / spacing_m**2)
    tri = np.repeat(np.arange(len(t)), n)
    r1, r2 = np.sqrt(rng.random(len(tri))), rng.random(len(tri))
    return (1 - r1)[:, None] * a[tri] + (r1 * (1 - r2))[:, None] * b[tri] + (r1 * r2)[:, None] * c[tri]
