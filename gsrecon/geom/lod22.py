"""LoD2.2 of one building: roof planes grown from its points, strips and coplanar patches merged, the
planes' partition of the footprint (:mod:`gsrecon.geom.roofs`) made a checked solid, the closest valid
model kept (:func:`lod22_solid`), and its chimneys added (:mod:`gsrecon.geom.chimneys`)."""

from __future__ import annotations

import dataclasses

import numpy as np

from gsrecon.core.errors import InputDataError
from gsrecon.geom.chimneys import ChimneyConfig, add_chimneys
from gsrecon.geom.model import RESIDUAL_CAP_M, RoofModel, capped_fit, checked_solid, rmse
from gsrecon.geom.raster import point_spacing
from gsrecon.geom.roofplanes import RoofPlane, RoofPlaneConfig, fit_plane, grow_roof_planes
from gsrecon.geom.roofpartition import partition_roof
from gsrecon.geom.roofs import PartitionConfig, plane_z
from gsrecon.geom.vegetation import VegetationConfig, crown_planes


@dataclasses.dataclass(frozen=True)
class Lod22Config:
    min_plane_area_m2: float = 6.0     # smaller roof patches (chimneys, dormers) are not roof planes
    small_plane_area_m2: float = 3.0   # also tried with planes down to this size; the closer valid model wins
    max_roof_rmse_m: float = 0.3       # a model farther (RMSE, residuals capped at 1 m) falls back to a box,
                                       # unless it is within half the box's own RMSE
    coplanar_deg: float = 5.0          # a smaller patch this parallel to a plane, and on it, joins it
    min_plane_width_m: float = 1.0     # narrower planes (ridge/valley strips) are not roof faces
    plane_penalty_m: float = 0.003     # model choice: each plane must lower the mean residual this much
    partition: PartitionConfig = dataclasses.field(default_factory=PartitionConfig)
    chimneys: ChimneyConfig = dataclasses.field(default_factory=ChimneyConfig)


def lod22_solid(bid: str, fp, z_base: float, pts: np.ndarray, cfg: Lod22Config = Lod22Config(),
                plane_cfg: RoofPlaneConfig = RoofPlaneConfig(), found: list[RoofPlane] | None = None,
                crowns: VegetationConfig | None = None) -> RoofModel:
    """LoD2.2 of one building (its footprint ``fp``, base height and points): the roof planes' partition
    of the footprint (``geom.roofs``), tried with the coplanar-merged planes down to
    ``small_plane_area_m2``, with those of at least ``min_plane_area_m2``, and with the unmerged patches
    down to ``small_plane_area_m2``; the valid model closer to all the building's points over it
    (``fit_m``) is kept, then its chimneys are added. ``found``: the planes :func:`grow_roof_planes` gives
    these points, where the caller has them. ``crowns`` (where the point rule told vegetation from roofs):
    the kept model's crown planes (:func:`~gsrecon.geom.vegetation.crown_planes`) are left out and the model
    made again without them, if it is valid; a model of crown planes only is no building (``vegetation``,
    its note saying why)."""
    spacing = point_spacing(pts)
    if found is None:
        found = grow_roof_planes(pts, plane_cfg, spacing_m=spacing)
    tol = plane_cfg.distance_m
    wide = _drop_strips(found, pts, cfg.min_plane_width_m, tol)
    tried = set()
    attempts, plane_sets = [], []
    for area, merge in [(a, True) for a in sorted({cfg.small_plane_area_m2, cfg.min_plane_area_m2})] + \
            [(cfg.small_plane_area_m2, False)]:
        planes = _merge_coplanar(wide, pts, spacing, area, cfg.coplanar_deg, tol, merge=merge)
        key = frozenset((np.sort(p.index).tobytes(), np.asarray(p.normal).tobytes(), float(p.d)) for p in planes)
        if not planes or key in tried:          # the same planes as a variant already tried: the same model
            continue
        tried.add(key)
        attempts.append(_partition_model(fp, pts, planes, cfg))
        plane_sets.append(planes)

    def without(i: int, k: int):        # variant i without its plane k: a new variant (None: nothing left)
        rest = [p for j, p in enumerate(plane_sets[i]) if j != k]
        if not rest:
            return None
        plane_sets.append(rest)
        return _partition_model(fp, pts, rest, cfg)

    best = _closest_valid(bid, attempts, z_base, cfg, without)
    if best.solid is not None and crowns is not None:
        best = _without_crowns(bid, fp, z_base, pts, best, attempts, plane_sets, cfg, crowns, tol)
    if best.solid is not None:
        return add_chimneys(bid, best, pts, fp, cfg.chimneys, tol, spacing) if cfg.chimneys.min_points else best
    return best


def _without_crowns(bid, fp, z_base, pts, best: RoofModel, attempts: list, plane_sets: list, cfg: Lod22Config,
                    crowns: VegetationConfig, tol: float) -> RoofModel:
    """``best`` made again without its crown planes (:func:`~gsrecon.geom.vegetation.crown_planes`), over
    the footprint without their regions that reach its outline (:func:`_without_crown_edges`: a crown the
    cluster took in is no part of the building), and that model again without its own, up to
    ``crowns.crown_rounds`` times (a second round takes the crowns' patches that the first model's partition
    had hidden in slivers): the last valid model, or ``best`` where the first is no valid solid; no model
    when every plane of ``best`` is a crown's."""
    model, fp_now, planes = best, fp, plane_sets[next(k for k, m in enumerate(attempts) if m.partition is best.partition)]
    dropped, cut_any = 0, False
    for _ in range(crowns.crown_rounds):
        drop = crown_planes(model.partition.regions, model.planes, pts, tol, crowns)
        if not drop:
            break
        rest = [p for j, p in enumerate(planes) if j not in drop]
        used = {k for _, k in model.partition.regions}
        if not rest or used <= set(drop):
            if model is best:
                return RoofModel(None, f"vegetation-like (every roof plane of its model is a crown's patch: "
                                       f"{len(drop)} plane(s))", vegetation=True)
            break
        if crowns.crown_max_share is not None and crowns.crown_max_share < 1:
            k = model.partition.plane_of(pts[:, :2])
            over = k >= 0
            if over.any() and float(np.isin(k[over], sorted(drop)).mean()) > crowns.crown_max_share:
                break                  # most of the roof: a rough roof, not a crown over it (crown_max_share)
        cut = _without_crown_edges(fp_now, model.partition.regions, set(drop)) if crowns.crown_cut else None
        again = None
        if cut is not None:
            again = _closest_valid(bid, [_partition_model(cut, pts, rest, cfg)], z_base, cfg)
            if again.solid is None:
                again, cut = None, None
        if again is None:
            again = _closest_valid(bid, [_partition_model(fp_now, pts, rest, cfg)], z_base, cfg)
        if again.solid is None:
            break
        model, planes, dropped = again, rest, dropped + len(drop)
        if cut is not None:
            fp_now, cut_any = cut, True
    if model is best:
        return best
    note = f", {dropped} crown plane(s) left out" + (", their edge cut off" if cut_any else "")
    return dataclasses.replace(model, footprint=fp_now if cut_any else None, note=model.note + note)


MIN_CUT_KEPT = 0.5     # a footprint cut by its crowns keeps at least this share of its area, or stays whole
MIN_CUT_EDGE_M = 0.5   # a crown's region shares more than this length of the outline to be cut off


def _without_crown_edges(fp, regions: list, drop: set):
    """``fp`` without the regions of the planes ``drop`` that share more than :data:`MIN_CUT_EDGE_M` of its
    outline (the largest piece left), or None where none does, or where less than :data:`MIN_CUT_KEPT` of it
    would be left.
    A crown's region inside the outline stays: the roof goes on under a crown over it."""
    import shapely

    outline = fp.exterior
    edge = [poly for poly, k in regions if k in drop and poly.boundary.intersection(outline).length > MIN_CUT_EDGE_M]
    if not edge:
        return None
    rest = shapely.make_valid(fp.difference(shapely.union_all(edge)))
    pieces = [g for g in getattr(rest, "geoms", [rest]) if g.geom_type == "Polygon" and not g.is_empty]
    if not pieces:
        return None
    kept = max(pieces, key=lambda g: g.area)
    return kept if kept.area >= MIN_CUT_KEPT * fp.area else None


MAX_LOW_PLANE_DROPS = 3   # variants made without a plane that came too near the base, per building


def _closest_valid(bid: str, attempts: list, z_base: float, cfg: Lod22Config, without=None) -> RoofModel:
    """Of the variants' models (:func:`_partition_model`, solids not yet made), the valid one of the lowest
    :func:`_score` (the earlier variant on a tie), its solid made and checked; solids are made in the order
    of the score and only until one is valid (the check costs as much as the partition). A variant whose
    solid fails because one of its planes comes within 0.5 m of the base over a cell (a plane extrapolated
    far from its points, or one on a low clutter patch: no roof) is tried again without that plane
    (``without(i, k)``: the variant made anew), up to :data:`MAX_LOW_PLANE_DROPS` times per building.
    Without a valid one: the last variant's reason, as the first failing check of partition, solid, fit
    says it."""
    why = [m.note if m.partition is None else None for m in attempts]
    pending = sorted((i for i, m in enumerate(attempts) if m.fit_m is not None), key=lambda i: _score(attempts[i], cfg))
    drops = 0
    while pending:
        i = pending.pop(0)
        m = attempts[i]
        solid, mesh, fail, low = checked_solid(bid, m.partition, m.planes, z_base)
        if solid is not None:
            return dataclasses.replace(m, solid=solid, mesh=mesh, checked=True)
        why[i] = f"roof planes {fail}: LoD1.2 box"
        if low is not None and without is not None and drops < MAX_LOW_PLANE_DROPS:
            drops += 1
            again = without(i, low)
            if again is not None:
                attempts.append(again)
                why.append(again.note if again.partition is None else None)
                if again.fit_m is not None:
                    pending.append(len(attempts) - 1)
                    pending.sort(key=lambda j: _score(attempts[j], cfg))
    if not attempts:
        return RoofModel(None, "no roof plane found: LoD1.2 box")
    m = attempts[-1]
    if why[-1] is None:                 # a partition whose fit failed: a failing solid is said first
        fail = checked_solid(bid, m.partition, m.planes, z_base)[2]
        why[-1] = f"roof planes {fail}: LoD1.2 box" if fail else m.note
    return RoofModel(None, why[-1])


def _partition_model(fp, pts: np.ndarray, planes: list, cfg: Lod22Config) -> RoofModel:
    """LoD2.2 from the planes' partition of the footprint (``geom.roofs``), short of its solid: the model
    with its partition, residuals and fit (``fit_m``), or why not (``fit_m`` None; ``partition`` None when
    the partition itself failed). :func:`_closest_valid` makes the solid."""
    labels = np.full(len(pts), -1, dtype=np.int64)
    for k, p in enumerate(planes):
        labels[p.index] = k
    pl = [(p.normal, p.d) for p in planes]
    try:
        part = partition_roof(fp, pl, pts, labels, cfg.partition)
    except (InputDataError, ValueError) as e:
        return RoofModel(None, f"roof planes did not make a solid ({e}): LoD1.2 box")
    k = part.plane_of(pts[:, :2])
    over = k >= 0
    if not (over & (labels >= 0)).any():
        return RoofModel(None, "no roof point over the model: LoD1.2 box", partition=part, planes=pl)
    resid = np.full(len(pts), np.nan)
    for kk in np.unique(k[over]):
        sel = k == kk
        resid[sel] = pts[sel, 2] - plane_z(*pl[kk], pts[sel, :2])
    ok = over & (labels >= 0)
    # the check uses residuals capped (RESIDUAL_CAP_M): a wrong model misses many points
    capped = float(np.sqrt(np.mean(np.minimum(np.abs(resid[ok]), RESIDUAL_CAP_M) ** 2)))
    # ... and the box it would replace is the yardstick: a noisy stepped roof may sit 0.3 m off its
    # points and still be far closer than one flat top
    z_box = float(np.median(pts[ok, 2]))
    box = float(np.sqrt(np.mean(np.minimum(np.abs(pts[ok, 2] - z_box), RESIDUAL_CAP_M) ** 2)))
    if capped > cfg.max_roof_rmse_m and capped > 0.5 * box:
        return RoofModel(None, f"roof model {capped:.2f} m RMSE (residuals capped at 1 m) from its points, the "
                               f"box {box:.2f} m: LoD1.2 box", partition=part, planes=pl)
    # every point over the model, not only those of its own planes: a model that leaves a face out
    # must not look better for it
    n_steps = sum(e.kind == "step" for e in part.edges)
    return RoofModel(None, f"LoD2.2 from {len(part.regions)} of {len(planes)} roof planes ({part.n_cells} cells, "
                           f"{n_steps} steps)", rmse(resid, ok), part, pl, capped_fit(resid, over), None, resid)


def _plane_width(xyz: np.ndarray, normal: np.ndarray) -> float:
    """Width of a plane's points across their long axis, in the plane (sqrt(12) x the minor std):
    strips along a ridge or a valley that RANSAC joins into a plane are narrow; roof faces are not."""
    c = xyz - xyz.mean(axis=0)
    c = c - np.outer(c @ normal, normal)
    sv = np.linalg.svd(c, compute_uv=False)
    return float(np.sqrt(12.0) * sv[1] / np.sqrt(max(len(xyz), 1)))


def _drop_strips(found: list, pts: np.ndarray, min_width_m: float, tol_m: float) -> list:
    """The planes without the strips along ridges and valleys that RANSAC joins into a plane: narrower
    than ``min_width_m`` *and* with most of their points (within ``tol_m``) on the wider planes. A narrow roof of its
    own (a low part between two high wings) keeps its plane."""
    wide = [p for p in found if _plane_width(pts[p.index], p.normal) >= min_width_m]
    out = []
    for p in found:
        if any(p is w for w in wide):
            out.append(p)
            continue
        q = pts[p.index]
        on_wide = np.zeros(len(q), dtype=bool)
        for w in wide:
            on_wide |= np.abs(q @ w.normal + w.d) <= tol_m
        if on_wide.mean() < 0.5:
            out.append(p)
    return out


# two patches are one plane when this share of their points lies close to the plane fitted to both
# (10 cm noise on one plane: 0.87 within 0.15 m; a 0.3 m step: 0.5; a 0.2 m step: 0.69)
_COPLANAR_SHARE = 0.8
_COPLANAR_SIGMAS = 2.5        # ... within this many times the patches' RMSE (at most the plane tolerance)


def face_area(idx: np.ndarray, normal: np.ndarray, spacing: float) -> float:
    """A roof plane's own area from its points ``idx``: their count x spacing² in plan, stretched by the
    slope (at most 5x)."""
    return len(idx) * spacing ** 2 / max(abs(float(normal[2])), 0.2)


def _merge_coplanar(found: list, pts: np.ndarray, spacing: float, min_area: float, coplanar_deg: float,
                    tol_m: float, merge: bool = True) -> list:
    """One plane per roof plane: patches lying on a larger plane (normal within ``coplanar_deg``, median
    distance within ``tol_m``, the plane tolerance) join it — a plane the building splits into disjoint faces
    (a wing's gable end crossing the main roof, a main roof split by a higher wing) is one plane, not
    several with steps between them. What remains under ``min_area`` (m² of roof face, from the point
    count and the slope) is dropped. Merged planes are refitted. ``merge=False``: only the area filter."""
    def area(idx, normal):
        return face_area(idx, normal, spacing)

    cos_lim = np.cos(np.radians(coplanar_deg))

    def one_plane(p, q) -> bool:
        """q lies on p, or one plane explains both about as well as each its own (in a noisy cloud
        RANSAC's inlier slab splits one flat roof into two patches tilted a degree or two apart)."""
        if float(np.median(np.abs(pts[q.index] @ p.normal + p.d))) <= tol_m:
            return True
        idx = np.concatenate([p.index, q.index])
        n, d, _ = fit_plane(pts[idx])
        # the tolerance follows the patches' own scatter: in a clean cloud a crease between two planes
        # a few degrees apart must not pass for noise
        tol = min(tol_m, _COPLANAR_SIGMAS * max(p.rmse_m, q.rmse_m))
        return float(np.mean(np.abs(pts[idx] @ n + d) <= tol)) >= _COPLANAR_SHARE

    groups: list[list] = []          # [plane, [index arrays]]
    for q in sorted(found, key=lambda p: -len(p.index)):
        for g in (groups if merge else []):
            p = g[0]
            if float(p.normal @ q.normal) >= cos_lim and one_plane(p, q):
                g[1].append(q.index)
                break
        else:
            groups.append([q, [q.index]])
    out = []
    for p, parts in groups:
        idx = np.concatenate(parts)
        if len(parts) > 1:
            n, d, r = fit_plane(pts[idx])
            p = RoofPlane(n, d, idx, r)
        if area(idx, p.normal) >= min_area:
            out.append(p)
    return out


def _score(m: RoofModel, cfg: Lod22Config) -> float:
    """Model choice: the mean capped residual over every point, plus ``plane_penalty_m`` per plane used —
    a plane has to explain points, not noise, to be worth its face."""
    return m.fit_m + cfg.plane_penalty_m * len(m.partition.regions)
