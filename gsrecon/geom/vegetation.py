"""Vegetation told from roofs by the points alone, and by the cloud's own classes where it has them.

:func:`point_vegetation` is the one rule for a cloud whose classes are not used (``points: auto``;
``never`` turns it off). It runs beside a tree mask too: a mask segmented from an orthophoto misses crowns
(on five demo runs' images-only clouds the rule took 1–3 crown models out of each, mean roof-plane F1 0.725 →
0.769, `docs/buildings.md`). A roof is made of planes; a crown is not, and a laser pulse goes into it:

- **roughness**: the RMS distance of a point's ``neighbors`` nearest points to their best plane (the
  smallest eigenvalue of their covariance). On a roof face it is the sensor's noise (centimetres); in a
  crown, decimetres. A point rougher than ``max_roughness_m`` is vegetation-like.
- **returns**: a point of a pulse that returned more than once (``number_of_returns > 1``) is evidence of
  a penetrable surface. Where the cloud's return numbers say something (some pulses returned once, some
  more), a point is vegetation-like when it is a multiple return rougher than half ``max_roughness_m``, or
  a point rougher than ``max_roughness_m`` where the laser entered nearby (at least ``entered`` of its
  neighbours are multiple returns): a roof of old tiles, a steep face or a small structure can be rough,
  but no pulse goes into it; a leafy crown gives multiple returns for only some of its pulses (the
  synthetic town's 40 %, swissSURFACE3D's 97 %), and its single returns are as rough as the rest of it.
  Clouds without return numbers (photogrammetry) rely on roughness alone: rougher than
  ``max_roughness_m``.
- **vote**: a point is vegetation when more than ``vote`` of its neighbours (itself included) are
  vegetation-like, which removes isolated rough points on roofs (chimneys, ridge points) and isolated
  smooth points in crowns.
- **roof readmission**: a vegetation point whose neighbourhood holds at least ``roof_share`` roof points,
  and which lies within ``max_roughness_m`` of their plane, is a roof point again: ridges and eaves, where
  a neighbourhood spans two faces or a face and a wall, stay with their roof.
- **plane support**, per cluster (the buildings stage, after the clusters are made): a cluster whose roof
  planes, grown from its points, hold less than ``min_plane_support`` of them, none of the planes as large
  as a roof face (``lod22.min_plane_area_m2``), is vegetation (:func:`plane_support`): a crown the point
  rule let through, whose points pass one by one as roof but make no roof together. A building that a crown
  touches keeps its roof faces, and its model.
- **crown planes**, per roof plane of a model (LoD2.2, where the plane-support test runs): a plane over
  whose region of the roof partition fewer than ``crown_on`` of the points lie on it (within the plane
  tolerance) and more than ``crown_below`` lie ``crown_depth_m`` or more below it is a patch of a crown
  (:func:`crown_planes`): a pulse goes into a crown and returns from inside it, while a roof hides what is
  under it; or, with as few points on it, whose on-plane points fill its tolerance band where the
  building's main roof's do not (``crown_scatter``). The model is made again without such planes, over the
  footprint without their regions on its outline (``crown_cut``); a model all of whose planes are crown
  planes is vegetation.

:func:`class_masks` reads ASPRS classes (2 ground, 3–5 vegetation, 6 building) and says whether they are
plausible: building points exist and stand above the ground.
"""

from __future__ import annotations

import dataclasses
import itertools
from typing import Literal

import numpy as np

from gsrecon.core.errors import ConfigError

@dataclasses.dataclass(frozen=True)
class VegetationConfig:
    points: Literal["auto", "never"] = "auto"   # the point rule, wherever the cloud's classes are not used
    neighbors: int = 16
    max_roughness_m: float = 0.10
    returns: bool = True              # multiple returns as evidence, where the cloud has return numbers
    vote: float = 0.5
    roof_share: float = 0.5
    entered: float = 0.25             # share of multiple returns among the neighbours: the laser went in
    min_plane_support: float = 0.5    # a cluster whose roof planes hold a smaller share of its points, and
                                      # none of them a roof face (lod22.min_plane_area_m2), is vegetation,
                                      # not a building (plane_support; 0: off)
    crown_on: float = 0.5             # a roof plane holding a smaller share of the points over its region ...
    crown_below: float = 0.25         # ... with a larger share crown_depth_m or more below it is a crown's
    crown_depth_m: float = 0.3        # patch (crown_planes; crown_on 0: off)
    crown_scatter: bool = True        # also a crown's patch: a plane whose points fill its tolerance band
                                      # instead of scattering as the building's roof does (crown_planes)
    crown_cut: bool = True            # the crown planes' regions on the footprint's outline cut off with them
    crown_rounds: int = 2             # models made again without their crown planes, per building (>= 1)
    crown_max_share: float | None = None   # a model keeps its planes when its crown planes would take more
                                      # than this share of its points, unless every plane is a crown's; None
                                      # (auto): IMAGE_CROWN_MAX_SHARE on a cloud without return numbers, 1 (off)
                                      # on lidar (crown_max_share_for)

    def __post_init__(self):
        if self.points not in ("auto", "never"):
            raise ConfigError(f"vegetation.points {self.points!r}: choose auto (the rule wherever the cloud's "
                              f"classes are not used) or never")
        if self.crown_max_share is not None and not 0 < self.crown_max_share <= 1:
            raise ConfigError(f"vegetation.crown_max_share must be in (0, 1] or null (auto), got {self.crown_max_share}")
        if self.neighbors < 4:
            raise ConfigError(f"vegetation.neighbors must be >= 4, got {self.neighbors}")
        if not self.max_roughness_m > 0:
            raise ConfigError(f"vegetation.max_roughness_m must be positive, got {self.max_roughness_m}")
        if self.crown_rounds < 1:
            raise ConfigError(f"vegetation.crown_rounds must be >= 1, got {self.crown_rounds}")
        if not self.crown_depth_m > 0:
            raise ConfigError(f"vegetation.crown_depth_m must be positive, got {self.crown_depth_m}")
        for name in ("vote", "roof_share", "entered", "min_plane_support", "crown_on", "crown_below"):
            if not 0 <= getattr(self, name) < 1:
                raise ConfigError(f"vegetation.{name} must be in [0, 1), got {getattr(self, name)}")


def plane_support(n_points: int, planes: list) -> float:
    """The share of a cluster's ``n_points`` that its roof planes (:func:`~gsrecon.geom.roofplanes.grow_roof_planes`,
    each point on one plane at most) hold. A roof is made of planes and its points lie on them (the Swiss
    lidar's buildings: 0.68-0.99); a crown's points scatter through a volume, and planes grown in it take a
    few patches (0.21 and 0.41 for its two crowns that make clusters of building size, none of them a roof
    face: the buildings stage asks both, `gsrecon.geom.buildings`)."""
    return sum(len(p.index) for p in planes) / n_points if n_points else 0.0


SCATTER_APART = 1.5   # the band's RMS (tolerance / sqrt 3) at least this many times the roof's: the scatter tells


NEIGHBOUR_M = 1e-6   # crown_planes: regions this close (they share a boundary or a corner) are beside each other


def crown_planes(regions: list, planes: list, pts: np.ndarray, distance_m: float, cfg: VegetationConfig) -> list[int]:
    """The planes (indices into ``planes``, (normal, d) each) whose region of a roof partition (``regions``:
    (polygon, plane index), :attr:`~gsrecon.geom.roofs.RoofPartition.regions`) looks like a crown's patch.
    Of the points ``pts`` over it, fewer than ``cfg.crown_on`` lie within ``distance_m`` of the plane (a
    roof region holds points above its plane: chimneys, dormers, a crown over it; and, where the partition
    errs, points of a lower roof), and

    - **depth**: more than ``cfg.crown_below`` lie ``cfg.crown_depth_m`` or more below it, and not within
      ``distance_m`` of the plane of a region beside it (within :data:`NEIGHBOUR_M`): a crown's patch holds
      returns from the crown's depth, a roof hides what is under it, and points of the next face below a
      region's plane are the partition's error (a line between two faces put a little off); or
    - **scatter** (``cfg.crown_scatter``): those within ``distance_m`` of the plane spread over the band,
      their RMS distance more than halfway from the building's roof to ``distance_m / sqrt 3`` (what points
      filling the band evenly give): a plane through the upper shell of a crown takes what lies near it. The
      building's roof is the region holding the most points on its plane, their RMS distance what a roof
      of this cloud gives: the sensor's noise on a synthetic roof (0.03 m), more on a real one (tiles,
      sag, the strips' offsets: 0.04-0.07 m on the Swiss lidar). It tells only where the band is
      :data:`SCATTER_APART` times as wide as that or more: a cloud whose roofs fill the band leaves it to
      the depth.

    The figures: `docs/buildings.md`."""
    import shapely

    from gsrecon.geom.roofs import plane_z

    if not cfg.crown_on:
        return []
    stats = []
    polys = np.asarray([poly for poly, _ in regions], dtype=object)
    for poly, k in regions:
        inside = shapely.contains_xy(poly, pts[:, 0], pts[:, 1])
        if inside.sum() < 3:
            continue
        over = pts[inside]
        r = over[:, 2] - plane_z(*planes[k], over[:, :2])
        on = np.abs(r) <= distance_m
        rms = float(np.sqrt(np.mean(r[on] ** 2))) if on.sum() >= 5 else None
        below = over[r <= -cfg.crown_depth_m]
        if len(below):      # on the plane of a region beside it: the partition's error, no crown's depth
            beside = {int(regions[j][1]) for j in np.flatnonzero(shapely.distance(poly, polys) <= NEIGHBOUR_M)}
            for j in sorted(beside - {int(k)}):
                below = below[np.abs(below[:, 2] - plane_z(*planes[j], below[:, :2])) > distance_m]
        stats.append((int(k), float(np.mean(on)), len(below) / len(r), int(on.sum()), rms))
    band = distance_m / np.sqrt(3.0)
    roof = max(stats, key=lambda t: t[3], default=None)
    scatter = cfg.crown_scatter and roof is not None and roof[4] is not None and band >= SCATTER_APART * roof[4]
    out = []
    for k, on_share, deep_share, _, rms in stats:
        deep = deep_share > cfg.crown_below
        spread = scatter and rms is not None and rms > (roof[4] + band) / 2
        if on_share < cfg.crown_on and (deep or spread):
            out.append(k)
    return out


IMAGE_CROWN_MAX_SHARE = 0.5   # crown_max_share (auto) on an image-based cloud (no return numbers)


def crown_max_share_for(cfg: VegetationConfig, has_returns: bool) -> VegetationConfig:
    """``cfg`` with ``crown_max_share`` chosen where it is None (auto). On lidar, 1 (no limit): a pulse goes
    into a crown and its patches are told by what lies below them. On an image-based cloud nothing lies below
    a surface, and a rough roof's faces (splatted mansard faces) pass the crown-plane test too: there a model
    whose crown planes would take more than half of its points keeps them (:data:`IMAGE_CROWN_MAX_SHARE`) —
    a crown over a roof covers a part of it; a model of crown patches only is still vegetation."""
    if cfg.crown_max_share is not None:
        return cfg
    return dataclasses.replace(cfg, crown_max_share=1.0 if has_returns else IMAGE_CROWN_MAX_SHARE)


def rule_applies(cfg: VegetationConfig) -> bool:
    """Whether :func:`point_vegetation` and the clusters' plane-support test run where the classes are not
    used (``cfg.points``: ``auto``, with or without a tree mask, on lidar and image-based clouds alike)."""
    return cfg.points == "auto"


def records_returns(number_of_returns: np.ndarray | None) -> bool:
    """Whether a cloud's ``number_of_returns`` (of all its points) says something: some pulses returned
    once and some more, as a laser's do. A field of ones, or of one constant, is a writer's default
    (OpenDroneMap writes ones for its photogrammetric clouds): an image-based cloud."""
    if number_of_returns is None or not len(number_of_returns):
        return False
    multi = np.asarray(number_of_returns) > 1
    return bool(multi.any() and not multi.all())


def uses_returns(cfg: VegetationConfig, number_of_returns: np.ndarray | None) -> bool:
    """Whether :func:`point_vegetation` reads the return numbers of a cloud, ``number_of_returns`` of all
    its points: ``cfg.returns``, where the cloud records them (:func:`records_returns`)."""
    return cfg.returns and records_returns(number_of_returns)


def _neighbourhoods(xyz: np.ndarray, k: int) -> np.ndarray:
    from scipy.spatial import cKDTree

    from gsrecon.core.runtime import num_threads

    local = xyz - xyz.min(axis=0)
    return cKDTree(local).query(local, k=min(k, len(xyz)), workers=num_threads())[1]


def _plane_stats(xyz: np.ndarray, idx: np.ndarray, weights: np.ndarray | None = None):
    """Per point: the (weighted) centroid, unit normal and RMS distance of its neighbours ``idx`` to their
    plane. ``weights`` selects which neighbours count (0/1): [N], one per point, or one per entry of ``idx``;
    a neighbourhood with fewer than three has roughness inf."""
    P = xyz[idx] - xyz[idx[:, :1]]                             # near each point: float64 stays exact
    w = (np.ones(idx.shape, dtype=np.float64) if weights is None else
         np.asarray(weights, dtype=np.float64) if np.shape(weights) == idx.shape else weights[idx].astype(np.float64))
    n = w.sum(axis=1)
    safe = np.maximum(n, 1.0)
    centre = np.einsum("nk,nki->ni", w, P) / safe[:, None]
    Q = (P - centre[:, None, :]) * np.sqrt(w)[:, :, None]
    evals, evecs = np.linalg.eigh(np.einsum("nki,nkj->nij", Q, Q) / safe[:, None, None])
    rough = np.sqrt(np.maximum(evals[:, 0], 0.0))
    rough[n < 3] = np.inf
    return centre, evecs[:, :, 0], rough


MASK_ROUNDS = 8   # roof_under_mask: rounds of readmission, each reaching about a neighbourhood farther in


def roof_under_mask(xyz: np.ndarray, masked: np.ndarray, cfg: VegetationConfig = VegetationConfig()) -> np.ndarray:
    """Of the points ``xyz`` (those above the ground), the ones a tree mask took (``masked``) that lie on a
    roof. A mask drawn on an orthophoto covers a crown's outline in plan, and where the crown overhangs a
    roof the laser still reaches the roof beside and through it (second returns): those points are the
    roof's, and without them the building's outline has a notch. A masked point is a roof point where at
    least half of its ``neighbors`` nearest roof points lie within twice the roof points' own
    neighbourhood radius (the median over them) and it lies within ``max_roughness_m`` of their plane,
    itself no rougher than that (:func:`point_vegetation` readmits a ridge point so); in rounds (at most
    :data:`MASK_ROUNDS`), the points readmitted counting as roof in the next, so that the roof is followed in
    from the mask's edge. A crown's own points lie above the roof, or beside it off its plane: they stay."""
    from scipy.spatial import cKDTree

    xyz = np.asarray(xyz, dtype=np.float64)
    masked = np.asarray(masked, dtype=bool)
    out = np.zeros(len(xyz), dtype=bool)
    k, tau = cfg.neighbors, cfg.max_roughness_m
    if not masked.any() or (~masked).sum() < k:
        return out
    origin = xyz.min(axis=0)
    local = xyz - origin
    free = np.flatnonzero(~masked)
    tree = cKDTree(local[free])
    reach = 2.0 * float(np.median(tree.query(local[free[:: max(1, len(free) // 20_000)]], k=k)[0][:, -1]))
    ask = np.flatnonzero(masked)
    # the roof points that can take part: those within reach of a masked point
    near = tree.query_ball_point(local[ask], reach)
    roof = free[np.unique(np.fromiter(itertools.chain.from_iterable(near), dtype=np.int64))].tolist()
    for _ in range(MASK_ROUNDS):
        if len(roof) < k or not len(ask):
            break
        pts = np.asarray(roof)
        d, nn = cKDTree(local[pts]).query(local[ask], k=k, distance_upper_bound=reach)
        on = np.isfinite(d)
        enough = on.sum(axis=1) >= k // 2
        if not enough.any():
            break
        rows, on = ask[enough], on[enough]
        # each asked point first (the frame _plane_stats centres on), then its roof neighbours, which alone count
        idx = np.column_stack([rows, np.where(on, pts[np.minimum(nn[enough], len(pts) - 1)], rows[:, None])])
        centre, normal, r = _plane_stats(xyz, idx, np.column_stack([np.zeros(len(rows)), on]))
        back = rows[(r <= tau) & (np.abs(np.einsum("ni,ni->n", centre, normal)) <= tau)]
        if not len(back):
            break
        out[back] = True
        roof.extend(back.tolist())
        ask = np.setdiff1d(ask, back, assume_unique=True)
    return out


def point_vegetation(xyz: np.ndarray, cfg: VegetationConfig = VegetationConfig(), *,
                     number_of_returns: np.ndarray | None = None, recorded: bool | None = None) -> np.ndarray:
    """True for the points of ``xyz`` (the points above the ground that could be roofs or crowns) that the
    rule of this module calls vegetation. ``number_of_returns``: theirs; ``recorded``: whether the cloud
    they come from records returns (:func:`records_returns` on all its points; None: judged on these). A part
    of a lidar cloud may hold single returns only, its crowns taken out by a tree mask: its roofs are still
    to be judged as returns allow, not by roughness alone (a noisy hip is as rough as a crown)."""
    xyz = np.asarray(xyz, dtype=np.float64)
    if len(xyz) < cfg.neighbors:
        return np.zeros(len(xyz), dtype=bool)
    idx = _neighbourhoods(xyz, cfg.neighbors)
    _, _, rough = _plane_stats(xyz, idx)
    tau = cfg.max_roughness_m
    like = rough > tau
    if number_of_returns is not None and cfg.returns and \
            (records_returns(number_of_returns) if recorded is None else recorded):
        multi = np.asarray(number_of_returns) > 1
        entered = multi[idx].mean(axis=1) >= cfg.entered
        like = (multi & (rough > tau / 2)) | ((rough > tau) & entered)
    veg = like[idx].mean(axis=1) > cfg.vote
    # ridges and eaves: a vegetation point on the plane of the roof points around it is a roof point
    roof = ~veg
    share = roof[idx].mean(axis=1)
    ask = np.flatnonzero(veg & (share >= cfg.roof_share))
    if len(ask):
        centre, normal, r = _plane_stats(xyz, idx[ask], roof)
        dist = np.abs(np.einsum("ni,ni->n", centre, normal))   # the point itself is at the origin
        back = (r <= cfg.max_roughness_m) & (dist <= cfg.max_roughness_m)
        veg[ask[back]] = False
    return veg
