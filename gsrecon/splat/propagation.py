"""GaussianPro-style progressive propagation (Cheng et al. 2024; splatting paper section 2.2).

On a reference view, every pixel of the rendered depth and normal becomes a plane in camera
space, n^T X + d = 0 with d = -z n^T K^-1 p~ (p~ the homogeneous pixel centre). Red-black
(checkerboard) passes replace each pixel's plane by the best of: its own, those of 8 neighbours
(distances 1 and ``far_px``, the pattern of ACMH), and random perturbations of its own. A plane is
scored by the normalised cross-correlation of a patch around the pixel with the patch warped
into each source view by the plane homography

    H = K_s (R - t n^T / d) K_r^-1,   (R, t) = source-from-reference,

cost = 1 - NCC averaged over the sources (or over the best ``cost_sources`` of them,
:func:`aggregate_cost`). Multi-view check: a propagated pixel is kept when at
least ``min_consistent`` sources agree (NCC above ``ncc_min``). Pixels whose kept propagated
depth differs from the rendered depth by more than ``rel_depth_threshold`` (or where nothing was
rendered) are back-projected and become new Gaussians (:func:`new_gaussians`). The propagated
normals are also the targets of L_normal.
"""

from __future__ import annotations

import dataclasses
import math

import torch
import torch.nn.functional as F

from gsrecon.splat.config import PropagationConfig
from gsrecon.splat.gaussians import View, rgb_to_sh_dc
from gsrecon.splat.sh import num_sh_bases


@dataclasses.dataclass
class Propagated:
    depth: torch.Tensor       # [H, W] camera z of the propagated planes (0 = none)
    normal: torch.Tensor      # [H, W, 3] camera-space unit normals
    cost: torch.Tensor        # [H, W] 1 - mean NCC
    valid: torch.Tensor       # [H, W] bool: multi-view consistent


def gray(img: torch.Tensor) -> torch.Tensor:
    return (0.299 * img[..., 0] + 0.587 * img[..., 1] + 0.114 * img[..., 2])


def pixel_grid(h: int, w: int, device=None) -> torch.Tensor:
    """Homogeneous pixel centres [H, W, 3]."""
    kw = dict(dtype=torch.float32, device=device)
    v, u = torch.meshgrid(torch.arange(h, **kw) + 0.5, torch.arange(w, **kw) + 0.5, indexing="ij")
    return torch.stack([u, v, torch.ones_like(u)], dim=-1)


def nearest_sources(ref: View, views: list[View], k: int) -> list[View]:
    """The ``k`` other views whose camera centres are nearest ``ref``'s."""
    c = ref.center
    others = [v for v in views if v.name != ref.name]
    others.sort(key=lambda v: float((v.center - c).norm()))
    return others[:k]


def covering_sources(ref: View, views: list[View], k: int, depth: torch.Tensor, alpha: torch.Tensor, *,
                     times: int = 2, stride: int = 8) -> list[View]:
    """The ``k`` other views that see most of ``ref``'s rendered surface (``depth`` [H, W, 1], alpha-normalised;
    ``alpha`` [H, W, 1]) ``times`` times over: chosen greedily, each adding the most surface points (every
    ``stride``-th pixel) seen by fewer than ``times`` of those chosen before; ties, and a view with nothing
    rendered, by camera-centre distance (:func:`nearest_sources`). Where a pixel is kept only when
    ``times`` sources agree on it, the nearest centres alone often leave the image's borders seen by one:
    in a flight block the nearest views lie along the strip, and the neighbouring strip's edge is left out."""
    order = nearest_sources(ref, views, len(views))
    on = (alpha[::stride, ::stride, 0] > 0.5) & (depth[::stride, ::stride, 0] > 0)
    if not on.any() or len(order) <= k:
        return order[:k]
    H, W = ref.height, ref.width
    rays = pixel_grid(H, W, depth.device)[::stride, ::stride][on] @ torch.linalg.inv(ref.K).T
    R, t = ref.viewmat[:3, :3], ref.viewmat[:3, 3]
    X = (rays * depth[::stride, ::stride][on] - t) @ R                      # camera -> world
    seen = []
    for s in order:
        c = X @ s.viewmat[:3, :3].T + s.viewmat[:3, 3]
        uv = c @ s.K.T
        z = uv[:, 2].clamp_min(1e-6)
        seen.append((c[:, 2] > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < s.width * z) & (uv[:, 1] >= 0)
                    & (uv[:, 1] < s.height * z))
    count = torch.zeros(len(X), dtype=torch.long, device=X.device)
    chosen: list[int] = []
    for _ in range(k):
        gain = [-1 if i in chosen else int((seen[i] & (count < times)).sum()) for i in range(len(order))]
        best = max(range(len(order)), key=lambda i: (gain[i], -i))           # the nearer view on a tie
        chosen.append(best)
        count += seen[best].long()
    return [order[i] for i in chosen]


def plane_depth(n: torch.Tensor, d: torch.Tensor, rays: torch.Tensor) -> torch.Tensor:
    """Depth z where rays K^-1 p~ [..., 3] meet planes (n [..., 3], d [...]): z = -d / n.ray."""
    den = (n * rays).sum(-1)
    return torch.where(den.abs() > 1e-6, -d / torch.where(den.abs() > 1e-6, den, torch.ones_like(den)),
                       torch.zeros_like(den))


class _Scorer:
    """NCC costs of planes at reference pixels against the source views."""

    def __init__(self, ref: View, sources: list[View], radius: int):
        self.H, self.W = ref.height, ref.width
        self.Kinv = torch.linalg.inv(ref.K)
        self.ref_gray = gray(ref.image)
        offs = torch.arange(-radius, radius + 1, 2, dtype=torch.float32, device=ref.image.device)
        oy, ox = torch.meshgrid(offs, offs, indexing="ij")
        self.offsets = torch.stack([ox.ravel(), oy.ravel()], -1)          # [P, 2]
        self.src = []
        Rr, tr = ref.viewmat[:3, :3], ref.viewmat[:3, 3]
        for s in sources:
            Rs, ts = s.viewmat[:3, :3], s.viewmat[:3, 3]
            R = Rs @ Rr.T
            t = ts - R @ tr
            self.src.append((s.K @ R @ self.Kinv, s.K @ t, gray(s.image)[None, None], s.width, s.height))
        # for costs(): each source's homography rows in grid_sample units ([-1, 1] across the
        # image, before the -1 shift), and their change over the patch offsets [3, P]
        self.src_grid = []
        for A, b, img, w, h in self.src:
            norm = torch.tensor([2.0 / w, 2.0 / h, 1.0], device=A.device)
            An, bn = A * norm[:, None], b * norm
            self.src_grid.append((An, bn, An[:, :2] @ self.offsets.T, img))

    def ref_patches(self, pix: torch.Tensor) -> torch.Tensor:
        """Reference intensities [M, P] of the patches around pixel centres pix [M, 2]."""
        q = pix[:, None, :] + self.offsets[None]
        return self._sample(self.ref_gray[None, None], q, self.W, self.H)

    @staticmethod
    def _sample(img, q, w, h):
        gx = q[..., 0] / w * 2 - 1
        gy = q[..., 1] / h * 2 - 1
        grid = torch.stack([gx, gy], -1)[None]                              # [1, M, P, 2]
        out = F.grid_sample(img, grid, mode="bilinear", padding_mode="zeros", align_corners=False)[0, 0]
        inside = (gx >= -1) & (gx <= 1) & (gy >= -1) & (gy <= 1)
        return torch.where(inside, out, torch.full_like(out, float("nan")))

    @staticmethod
    def centred(ref_patch: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The reference patches minus their means, and their sums of squares (what NCC needs)."""
        a = ref_patch - ref_patch.mean(-1, keepdim=True)
        return a, (a * a).sum(-1)

    def costs(self, pix: torch.Tensor, n: torch.Tensor, d: torch.Tensor, a: torch.Tensor, aa: torch.Tensor) -> torch.Tensor:
        """Per-source NCC [S, M] of planes (n [M, 3], d [M]) at pixels pix [M, 2]; ``a``, ``aa``
        from :meth:`centred` of the pixels' reference patches. Same as :meth:`costs_reference`
        up to rounding, with fewer passes over [M, P] arrays: the homography is linear, so each
        image coordinate is (its value at the patch centre) + (its change over the offsets), with
        the grid_sample normalisation folded into the source's matrix; and NCC uses
        sum(a s) = sum(a (s - mean s)) since a sums to 0."""
        P = self.offsets.shape[0]
        ph = torch.cat([pix, torch.ones_like(pix[:, :1])], -1)              # [M, 3]
        c = (n @ self.Kinv) / _safe(d)[:, None]                            # K^-T n / d
        cq = (ph * c).sum(-1)[:, None] + c[:, :2] @ self.offsets.T          # [M, P]
        out = []
        for A, b, A_off, img in self.src_grid:
            centre = ph @ A.T                                               # [M, 3]
            gx, gy, z = (centre[:, r:r + 1] + A_off[r][None] - b[r] * cq for r in range(3))
            # a patch with a sample behind the source camera is bad whatever its samples: those are
            # divided by a clamped z only to stay finite (reductions and float ops here; bool [M, P]
            # masks and torch.where are several times slower on the CPU)
            behind = z.amin(-1) <= 1e-6
            z = z.clamp_min(1e-6)
            gx, gy = gx.div_(z).sub_(1), gy.div_(z).sub_(1)                  # in [-1, 1] inside the image
            bad = (torch.maximum(gx.abs(), gy.abs()).amax(-1) > 1) | behind   # a sample outside, or behind
            s = F.grid_sample(img, torch.stack([gx, gy], -1)[None], mode="bilinear", padding_mode="zeros",
                              align_corners=False)[0, 0]
            ss = (s * s).sum(-1) - s.sum(-1) ** 2 / P
            ncc = (a * s).sum(-1) / torch.sqrt(aa * ss.clamp_min(0) + 1e-10)
            out.append(torch.where(bad, torch.full_like(ncc, -1.0), ncc))
        return torch.stack(out)

    def costs_reference(self, pix: torch.Tensor, n: torch.Tensor, d: torch.Tensor, ref_patch: torch.Tensor) -> torch.Tensor:
        """Per-source NCC [S, M] of planes (n [M, 3], d [M]) at pixels pix [M, 2]: the plain
        per-patch-point version :meth:`costs` is checked against."""
        q = pix[:, None, :] + self.offsets[None]                            # [M, P, 2]
        qh = torch.cat([q, torch.ones_like(q[..., :1])], -1)               # [M, P, 3]
        c = (n @ self.Kinv) / _safe(d)[:, None]                          # K^-T n / d
        cq = (qh * c[:, None, :]).sum(-1)                                  # [M, P]
        a = ref_patch - ref_patch.mean(-1, keepdim=True)
        out = []
        for A, b, img, w, h in self.src:
            ps = qh @ A.T - b[None, None] * cq[..., None]                  # [M, P, 3]
            z = ps[..., 2]
            ok = z > 1e-6
            uv = ps[..., :2] / torch.where(ok, z, torch.ones_like(z))[..., None]
            s = self._sample(img, uv, w, h)
            s = torch.where(ok, s, torch.full_like(s, float("nan")))
            bad = torch.isnan(s).any(-1)
            s = torch.nan_to_num(s)
            bm = s - s.mean(-1, keepdim=True)
            ncc = (a * bm).sum(-1) / torch.sqrt((a * a).sum(-1) * (bm * bm).sum(-1) + 1e-10)
            out.append(torch.where(bad, torch.full_like(ncc, -1.0), ncc))
        return torch.stack(out)


def aggregate_cost(ncc: torch.Tensor, best: int = 0) -> torch.Tensor:
    """A plane's cost [M] from its per-source NCC [S, M]: 1 - the mean NCC of the ``best`` highest sources
    (0 or >= S: of all of them). With ``best`` = the sources a pixel must agree with, a source that does not
    see the patch (NCC -1) no longer pulls down a plane the others confirm."""
    if 0 < best < ncc.shape[0]:
        ncc = ncc.topk(best, dim=0).values
    return 1 - ncc.mean(0)


def _safe(d: torch.Tensor) -> torch.Tensor:
    return torch.where(d.abs() > 1e-6, d, torch.full_like(d, -1e-6))


def _random_normal_perturbation(n: torch.Tensor, max_deg: float, gen: torch.Generator) -> torch.Tensor:
    r = torch.randn(n.shape, generator=gen, device=gen.device).to(n.device) * math.radians(max_deg)
    return F.normalize(n + r, dim=-1)


def _retry(changed_at: torch.Tensor, nb: torch.Tensor, last: torch.Tensor) -> torch.Tensor:
    """Which of a step's pixels try their neighbour ``nb``'s plane: those it changed at or after the step
    at which they last tried it (``last``; -1: never). The others would score it as then, no lower than
    their cost, which only falls."""
    return torch.nonzero(changed_at[nb] >= last).squeeze(1)


@torch.no_grad()
def propagate(ref: View, depth: torch.Tensor, normal_world: torch.Tensor, alpha: torch.Tensor,
              sources: list[View], cfg: PropagationConfig, generator: torch.Generator,
              region: torch.Tensor | None = None) -> Propagated:
    """Propagate planes on ``ref`` from its rendered ``depth`` [H, W, 1] (alpha-normalised),
    ``normal_world`` [H, W, 3] and ``alpha`` [H, W, 1], scored against ``sources``. ``region`` [H, W]
    (bool): the pixels to search and return (the others are not scored and come back invalid); None:
    every pixel. The random perturbations drawn do not depend on the region, so away from its edge (a
    few neighbour distances, over which planes travel in the passes) the planes are those of the search
    over every pixel."""
    H, W = ref.height, ref.width
    scorer = _Scorer(ref, sources, cfg.patch_radius_px)
    dev = depth.device
    pix_h = pixel_grid(H, W, dev)
    rays = pix_h @ scorer.Kinv.T                                           # K^-1 p~
    R = ref.viewmat[:3, :3]
    n = F.normalize(normal_world[..., :3], dim=-1) @ R.T                   # camera space
    n = torch.where((n * rays).sum(-1, keepdim=True) > 0, -n, n)           # facing the camera
    z = depth[..., 0].clone()
    has = (alpha[..., 0] > 0.5) & (z > 0)
    # pixels with nothing rendered start with a fronto-parallel plane at the median depth
    zmed = z[has].median() if has.any() else torch.tensor(1.0, device=dev)
    z = torch.where(has, z, zmed)
    n = torch.where(has[..., None], n, torch.tensor([0.0, 0.0, -1.0], device=dev))
    d = -z * (n * rays).sum(-1)
    pix = pix_h[..., :2].reshape(-1, 2)
    ref_patch = scorer.ref_patches(pix)
    flat_var = ref_patch.var(-1) < 1e-5                                     # textureless: NCC undefined
    a, aa = scorer.centred(ref_patch)

    def score(nn, dd, sel=None):
        """cost [M'] and per-source NCC [S, M'] of planes (nn, dd) at the pixels ``sel``."""
        nn, dd = nn.reshape(-1, 3), dd.reshape(-1)
        if sel is None:
            ncc = scorer.costs(pix, nn, dd, a, aa)
        else:
            ncc = scorer.costs(pix[sel], nn[sel], dd[sel], a[sel], aa[sel])
        return aggregate_cost(ncc, cfg.cost_sources), ncc

    inside = None if region is None else region.reshape(-1)
    act = None if region is None else torch.nonzero(inside).squeeze(1)

    def score_region(nn, dd):
        """score() over the region, at full size: cost inf and NCC -1 outside it."""
        if act is None:
            return score(nn, dd)
        c, ncc = score(nn, dd, act)
        full_c = torch.full((H * W,), float("inf"), device=dev)
        full_ncc = torch.full((ncc.shape[0], H * W), -1.0, device=dev)
        full_c[act], full_ncc[:, act] = c, ncc
        return full_c, full_ncc

    cost, ncc0 = score_region(n, d)
    # search "seen": only the pixels that at least min_consistent sources see at the start (a source
    # that does not see the whole patch scores -1); the others could only become valid by a plane that
    # moves their patch into another view
    seen = (ncc0 > -1).sum(0) >= cfg.min_consistent
    if inside is not None:
        seen &= inside
    n, d, rays_f = n.reshape(-1, 3), d.reshape(-1), rays.reshape(-1, 3)
    red = ((torch.arange(H, device=dev)[:, None] + torch.arange(W, device=dev)[None]) % 2 == 0).reshape(-1)
    offsets = [(0, 1), (0, -1), (1, 0), (-1, 0), (0, cfg.far_px), (0, -cfg.far_px), (cfg.far_px, 0), (-cfg.far_px, 0)]
    # the step at which each pixel's plane last changed, and at which it last tried its neighbours' planes:
    # a neighbour's plane that has not changed since is not tried again (:func:`_retry`), so the later
    # passes score the neighbours' planes only around what moved
    changed_at = torch.full((H * W,), -1, dtype=torch.long, device=dev)
    tried_at = torch.full((H * W,), -1, dtype=torch.long, device=dev)
    step = 0
    for _ in range(cfg.passes):
        for colour in (red, ~red):
            searched = inside if cfg.search == "all" else seen
            sel = torch.nonzero(colour if searched is None else colour & searched).squeeze(1)
            # the candidates at this colour's pixels only: the neighbours' planes (edge-replicated), gathered
            # before any update of this step, and perturbations of the pixels' own (drawn at every pixel, so
            # that the random stream does not depend on which pixels are searched)
            sy, sx = sel // W, sel % W
            last = tried_at[sel]
            cands = []
            for dy, dx in offsets:
                nb = (sy + dy).clamp(0, H - 1) * W + (sx + dx).clamp(0, W - 1)
                cands.append((n[nb], d[nb], _retry(changed_at, nb, last)))
            for _k in range(cfg.n_random):
                pn = _random_normal_perturbation(n, cfg.perturb_normal_deg, generator)
                zz = plane_depth(n, d, rays_f)
                u = torch.rand(zz.shape, generator=generator, device=generator.device).to(dev)
                pz = zz * (1 + cfg.perturb_depth_ratio * (2 * u - 1))
                cands.append((pn[sel], (-pz * (pn * rays_f).sum(-1))[sel], None))
            pix_s, a_s, aa_s, rays_s = pix[sel], a[sel], aa[sel], rays_f[sel]
            n_s, d_s, cost_s = n[sel], d[sel], cost[sel]
            moved = torch.zeros(len(sel), dtype=torch.bool, device=dev)
            for cn, cd, at in cands:
                # a neighbour's plane (or a perturbation), evaluated at this colour's pixels: at ``at`` (those
                # whose neighbour changed since they last tried it) or, None, at all of them
                if at is not None and len(at) == len(sel):
                    at = None
                if at is None:
                    p_s, an_s, aan_s, r_s, c_s = pix_s, a_s, aa_s, rays_s, cost_s
                elif len(at) == 0:
                    continue
                else:
                    cn, cd = cn[at], cd[at]
                    p_s, an_s, aan_s, r_s, c_s = pix_s[at], a_s[at], aa_s[at], rays_s[at], cost_s[at]
                c_cost = aggregate_cost(scorer.costs(p_s, cn, cd, an_s, aan_s), cfg.cost_sources)
                better = (c_cost < c_s) & (plane_depth(cn, cd, r_s) > 0)
                kb = torch.nonzero(better).squeeze(1) if at is None else at[better]
                n_s[kb] = cn[better]
                d_s[kb] = cd[better]
                cost_s[kb] = c_cost[better]
                moved[kb] = True
            n[sel], d[sel], cost[sel] = n_s, d_s, cost_s
            changed_at[sel[moved]] = step
            tried_at[sel] = step
            step += 1
    n, d, cost = n.reshape(H, W, 3), d.reshape(H, W), cost.reshape(H, W)
    _, ncc = score_region(n, d)
    consistent = (ncc > cfg.ncc_min).sum(0).reshape(H, W) >= cfg.min_consistent
    zp = plane_depth(n, d, rays)
    valid = consistent & (zp > 0) & ~flat_var.reshape(H, W)
    return Propagated(torch.where(valid, zp, torch.zeros_like(zp)), n, cost, valid)


@torch.no_grad()
def new_gaussians(ref: View, prop: Propagated, depth: torch.Tensor, alpha: torch.Tensor, cfg: PropagationConfig,
                  generator: torch.Generator, max_sh_degree: int) -> dict[str, torch.Tensor] | None:
    """Raw parameters of Gaussians at the back-projected pixels where the propagated depth
    disagrees with the rendered one (or nothing was rendered); None when there are none."""
    z = depth[..., 0]
    rendered = alpha[..., 0] > 0.5
    rel = (prop.depth - z).abs() / prop.depth.clamp_min(1e-6)
    pick = prop.valid & (~rendered | (rel > cfg.rel_depth_threshold))
    idx = torch.nonzero(pick.reshape(-1)).squeeze(1)
    if len(idx) == 0:
        return None
    if len(idx) > cfg.max_new:
        idx = idx[torch.randperm(len(idx), generator=generator, device=generator.device).to(idx.device)[:cfg.max_new]]
    H, W = z.shape
    pix = pixel_grid(H, W, z.device).reshape(-1, 3)[idx]
    Kinv = torch.linalg.inv(ref.K)
    zc = prop.depth.reshape(-1)[idx]
    Xc = (pix @ Kinv.T) * zc[:, None]
    R, t = ref.viewmat[:3, :3], ref.viewmat[:3, 3]
    Xw = (Xc - t) @ R                                                       # R^T (Xc - t)
    nw = prop.normal.reshape(-1, 3)[idx] @ R                                # camera -> world
    # rotation whose third axis is the normal: thin along it, one pixel footprint across
    q = _quat_z_to(nw)
    size = zc / ref.K[0, 0]
    scales = torch.stack([size, size, size * 0.1], -1)
    rgb = ref.image.reshape(-1, 3)[idx]
    m = len(idx)
    o = cfg.new_opacity
    return {"means": Xw, "log_scales": torch.log(scales), "quats": q,
            "opacity_logits": torch.full((m,), math.log(o / (1 - o)), device=z.device),
            "sh_dc": rgb_to_sh_dc(rgb)[:, None, :],
            "sh_rest": torch.zeros(m, num_sh_bases(max_sh_degree) - 1, 3, device=z.device)}


def _quat_z_to(n: torch.Tensor) -> torch.Tensor:
    """Quaternions (w, x, y, z) rotating +z onto unit vectors ``n`` [M, 3]."""
    z = torch.tensor([0.0, 0.0, 1.0], device=n.device).expand_as(n)
    axis = torch.cross(z, n, dim=-1)
    w = 1.0 + (z * n).sum(-1, keepdim=True)
    q = torch.cat([w, axis], -1)
    # n = -z: any axis perpendicular to z
    flip = w[:, 0] < 1e-6
    q[flip] = torch.tensor([0.0, 1.0, 0.0, 0.0], device=n.device)
    return F.normalize(q, dim=-1)
