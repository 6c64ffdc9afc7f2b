"""The LightningModule of per-block training (manual optimisation: the number of Gaussians
changes during training, so the optimiser's state is edited in place by the densifier).

Determinism and resume: the view of iteration ``it`` comes from a permutation seeded by
(seed, epoch), and every random draw of densification from a generator seeded by (seed, it), so a
run resumed from a checkpoint takes exactly the steps an uninterrupted run takes. A checkpoint
holds the Gaussians (any count), the Adam moments and the densifier's accumulators.
"""

from __future__ import annotations

import math
import pathlib

import torch

try:
    import lightning.pytorch as pl
except ImportError:  # pragma: no cover - lightning is a dependency
    import pytorch_lightning as pl

from gsrecon.core.io.rasters import write_image
from gsrecon.splat.gaussians import PARAM_NAMES, Gaussians, View
from gsrecon.splat.losses import depth_normals, expected_depth, normal_loss, photometric_loss, psnr, scale_loss, ssim
from gsrecon.splat.propagation import nearest_sources, new_gaussians, propagate
from gsrecon.splat.sh import sh_degree_at
from gsrecon.splat.strategy import Densifier, replace_parameters


# the trainer writes the logged scalars every LOG_EVERY steps (its log_every_n_steps); a self.log call
# costs about a millisecond, so the per-step scalars are logged on those steps only
LOG_EVERY = 10


def view_order(it: int, n_views: int, seed: int) -> int:
    """Index of the training view of iteration ``it`` (1-based): each epoch a seeded permutation."""
    epoch, pos = divmod(it - 1, n_views)
    g = torch.Generator().manual_seed(seed * 100_003 + epoch)
    return int(torch.randperm(n_views, generator=g, device=g.device)[pos])


def means_lr(it: int, cfg, extent: float) -> float:
    """Position learning rate: log-linear from lr_means to lr_means_final over the run, times
    the block extent (as in 3DGS)."""
    t = min(max(it / max(cfg.iterations, 1), 0.0), 1.0)
    lr = math.exp((1 - t) * math.log(cfg.lr_means) + t * math.log(cfg.lr_means_final))
    return lr * extent


class SplatModule(pl.LightningModule):
    def __init__(self, gaussians: Gaussians, views: list[View], cfg, extent: float):
        super().__init__()
        self.automatic_optimization = False
        self.gaussians = gaussians
        self.views = views
        self.cfg = cfg
        self.extent = float(extent)
        self.densifier = Densifier(cfg.densify, extent)
        self.register_buffer("background", torch.zeros(3), persistent=False)
        # per view: (world normals [H, W, 3], valid [H, W, 1]) of its last propagation (L_normal targets)
        self.propagated: dict[str, tuple[torch.Tensor, torch.Tensor]] = {}

    # optimiser: one param group per parameter, named after it
    def configure_optimizers(self):
        c = self.cfg
        lrs = {"means": means_lr(0, c, self.extent), "log_scales": c.lr_scales, "quats": c.lr_quats,
               "opacity_logits": c.lr_opacity, "sh_dc": c.lr_sh, "sh_rest": c.lr_sh / 20.0}
        return torch.optim.Adam([{"params": [getattr(self.gaussians, n)], "lr": lrs[n], "name": n}
                                 for n in PARAM_NAMES], eps=1e-15)

    def on_fit_start(self) -> None:
        # the trainer has moved the Gaussians to its device; the views and the restored normals follow
        self.views = [v.to(self.device) for v in self.views]
        self.propagated = {k: (n.to(self.device), v.to(self.device)) for k, (n, v) in self.propagated.items()}

    def train_dataloader(self):
        return torch.utils.data.DataLoader(range(self.cfg.iterations), batch_size=None, shuffle=False)

    def sh_degree(self, it: int) -> int:
        return sh_degree_at(it, self.gaussians.max_sh_degree, self.cfg.sh_interval)

    def losses(self, view: View, it: int) -> tuple[torch.Tensor, dict, object]:
        c = self.cfg
        res = self.gaussians.render(view, sh_degree=self.sh_degree(it), background=self.background,
                                    tile_size=c.tile_size)
        photo = photometric_loss(res.color, view.image, c.lambda_ssim)
        loss = photo
        parts = {"photometric": photo.detach()}
        if c.beta_normal > 0 and it > c.normal_from_iter:
            if view.name in self.propagated:
                target, valid = self.propagated[view.name]
            else:
                depth = expected_depth(res.depth, res.alpha)
                target, valid = depth_normals(depth.detach(), view.K, view.viewmat, view.camera_model)
            ln = normal_loss(res.normal, res.alpha, target, valid)
            loss = loss + c.beta_normal * ln
            parts["normal"] = ln.detach()
        if c.gamma_scale > 0:
            ls = scale_loss(self.gaussians.scales) / self.extent
            loss = loss + c.gamma_scale * ls
            parts["scale"] = ls.detach()
        return loss, parts, res

    def training_step(self, batch, batch_idx):
        it = self.global_step + 1
        view, loss, parts, res, stats = self.step(it)
        for k in ("cloned", "split", "pruned", "propagated"):
            if k in stats:
                self.log(f"densify/{k}", float(stats[k]))
        if it % LOG_EVERY == 0:
            self.log("train/loss", loss.detach(), prog_bar=True)
            for k, v in parts.items():
                self.log(f"train/{k}", v)
            self.log("train/n_gaussians", float(len(self.gaussians)), prog_bar=True)
        if self.cfg.log_images_every and it % self.cfg.log_images_every == 0:
            self._log_images(view, res, it)
        return loss.detach()

    def step(self, it: int):
        """Iteration ``it``: render, losses, backward, optimiser step, densification and propagation
        (the tensor work, on the module's device); returns (view, loss, loss parts, render, counts)."""
        c = self.cfg
        view = self.views[view_order(it, len(self.views), c.seed)]
        opt = self.optimizers()
        raw = opt.optimizer
        for g in raw.param_groups:
            if g["name"] == "means":
                g["lr"] = means_lr(it, c, self.extent)
        loss, parts, res = self.losses(view, it)
        opt.zero_grad(set_to_none=True)
        self.manual_backward(loss)
        if c.densify.start_iter < it <= c.densify.stop_iter and res.means2d.grad is not None:
            self.densifier.accumulate(res.means2d.grad, res.radii, view.width, view.height)
        opt.step()
        gen = torch.Generator().manual_seed(c.seed * 1_000_003 + it)
        stats = self.densifier.step(it, self.gaussians, raw, gen)
        pc = c.propagation
        if pc.interval and pc.start_iter < it <= pc.stop_iter and it % pc.interval == 0:
            stats["propagated"] = self._propagate(view, res, raw, gen)
        return view, loss, parts, res, stats

    @torch.no_grad()
    def _propagate(self, view: View, res, optimizer, gen: torch.Generator) -> int:
        """GaussianPro step on ``view``: propagate planes, add Gaussians where the propagated depth
        disagrees with the rendered one, keep the propagated normals as L_normal targets."""
        pc = self.cfg.propagation
        depth = expected_depth(res.depth.detach(), res.alpha.detach())
        prop = propagate(view, depth, res.normal.detach(), res.alpha.detach(),
                         nearest_sources(view, self.views, pc.n_sources), pc, gen)
        R = view.viewmat[:3, :3]
        self.propagated[view.name] = (prop.normal @ R, prop.valid[..., None])
        extra = new_gaussians(view, prop, depth, res.alpha.detach(), pc, gen, self.gaussians.max_sh_degree)
        if extra is None:
            return 0
        room = self.cfg.densify.max_gaussians - len(self.gaussians)
        if room <= 0:
            return 0
        extra = {k: v[:room] for k, v in extra.items()}
        n_new = len(extra["means"])
        replace_parameters(self.gaussians, optimizer, None, extra)
        self.densifier.extend(n_new)
        return n_new

    @torch.no_grad()
    def _log_images(self, view: View, res, it: int) -> None:
        logger = self.logger
        if logger is None or not hasattr(logger, "experiment"):
            return
        ex = logger.experiment
        pair = torch.cat([res.color.clamp(0, 1), view.image], dim=1).permute(2, 0, 1)
        ex.add_image("render_vs_image", pair, it)
        d = expected_depth(res.depth, res.alpha)
        on = d[res.alpha > 0.5]
        if on.numel():
            lo, hi = on.min(), on.max()
            ex.add_image("depth", ((d - lo) / (hi - lo + 1e-9)).clamp(0, 1).permute(2, 0, 1), it)
        n = torch.nn.functional.normalize(res.normal, dim=-1)
        ex.add_image("normal", ((n + 1) / 2).permute(2, 0, 1), it)
        ex.add_scalar("train/psnr", psnr(res.color, view.image), it)
        ex.add_scalar("train/ssim", float(ssim(res.color.clamp(0, 1), view.image)), it)

    # checkpoints hold Gaussians of any count
    def on_save_checkpoint(self, checkpoint: dict) -> None:
        checkpoint["gaussian_shapes"] = {n: tuple(getattr(self.gaussians, n).shape) for n in PARAM_NAMES}
        checkpoint["densifier"] = self.densifier.state_dict()
        checkpoint["propagated"] = {k: (n.clone(), v.clone()) for k, (n, v) in self.propagated.items()}

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        shapes = checkpoint["gaussian_shapes"]
        for n in PARAM_NAMES:
            setattr(self.gaussians, n, torch.nn.Parameter(torch.zeros(shapes[n], device=self.device)))
        self.densifier.load_state_dict(checkpoint["densifier"])
        self.propagated = dict(checkpoint.get("propagated", {}))


@torch.no_grad()
def evaluate_views(gaussians: Gaussians, views: list[View], *, sh_degree: int, tile_size: int | None = None,
                   save_dir=None, save: int = 2) -> dict:
    """PSNR / SSIM / L1 over ``views`` (the held-out ones); with ``save_dir``, the first ``save`` views'
    renders and photos as ``NAME_render.png`` and ``NAME_true.png`` there (the report shows them)."""
    rows = []
    dev = gaussians.means.device
    for i, v in enumerate(views):
        v = v.to(dev)
        res = gaussians.render(v, sh_degree=sh_degree, tile_size=tile_size)
        img = res.color.clamp(0, 1)
        if save_dir is not None and i < save:
            stem = pathlib.Path(save_dir) / pathlib.Path(v.name).stem
            stem.parent.mkdir(parents=True, exist_ok=True)
            for suffix, pic in (("_render.png", img), ("_true.png", v.image)):
                write_image(f"{stem}{suffix}", (pic.clamp(0, 1) * 255).round().byte().cpu().numpy())
        rows.append({"name": v.name, "psnr_db": psnr(img, v.image), "ssim": float(ssim(img, v.image)),
                     "l1": float((img - v.image).abs().mean())})
    if not rows:
        return {"n_views": 0}
    mean = {k: sum(r[k] for r in rows) / len(rows) for k in ("psnr_db", "ssim", "l1")}
    return {"n_views": len(rows), **mean, "views": rows}

