"""Adaptive density control of 3DGS (Kerbl et al. 2023, section 5.2): clone small Gaussians and
split large ones where the accumulated screen-space position gradient is high, prune transparent
and oversized ones, and reset opacities now and then. The optimiser's Adam moments follow every
change (new Gaussians start with zero moments), so training continues without a restart.

Screen-space gradients are measured in NDC units (pixel gradient x half the image size), so the
thresholds mean the same at every resolution, as in 3DGS and gsplat.
"""

from __future__ import annotations

import torch

from gsrecon.splat.config import DensifyConfig
from gsrecon.splat.gaussians import PARAM_NAMES, Gaussians
from gsrecon.splat.projection import quat_to_rotmat


def replace_parameters(gaussians: Gaussians, optimizer: torch.optim.Optimizer, keep: torch.Tensor | None,
                       extra: dict[str, torch.Tensor] | None = None) -> None:
    """Keep the rows ``keep`` (bool [N] or None for all) of every parameter and append the rows
    of ``extra``; the optimiser's per-parameter state is cut and extended the same way (zeros
    for new rows). Each parameter has its own param group, named after it."""
    groups = {g["name"]: g for g in optimizer.param_groups}
    for name in PARAM_NAMES:
        old = getattr(gaussians, name)
        data = old.data if keep is None else old.data[keep]
        add = None if extra is None else extra[name].to(data)
        new = torch.nn.Parameter(torch.cat([data, add]) if add is not None else data.clone())
        group = groups[name]
        state = optimizer.state.pop(old, None)
        if state:
            for key, value in list(state.items()):
                if isinstance(value, torch.Tensor) and value.shape == old.shape:
                    v = value if keep is None else value[keep]
                    state[key] = torch.cat([v, torch.zeros_like(add)]) if add is not None else v.clone()
            optimizer.state[new] = state
        group["params"] = [new]
        setattr(gaussians, name, new)


class Densifier:
    """Accumulates screen-space gradients between densification steps; its state is part of a
    training checkpoint (see :meth:`state_dict`)."""

    def __init__(self, cfg: DensifyConfig, scene_extent: float):
        self.cfg = cfg
        self.extent = float(scene_extent)
        self._zeros(0, torch.device("cpu"))

    def _zeros(self, n: int, device: torch.device) -> None:
        self.grad_sum = torch.zeros(n, device=device)
        self.count = torch.zeros(n, device=device)
        self.max_radius = torch.zeros(n, device=device)

    def _fit(self, n: int, device: torch.device) -> None:
        if self.grad_sum.shape[0] != n:
            self._zeros(n, device)
        elif self.grad_sum.device != device:      # restored from a checkpoint onto another device
            self.grad_sum, self.count, self.max_radius = (t.to(device) for t in
                                                          (self.grad_sum, self.count, self.max_radius))

    def accumulate(self, means2d_grad: torch.Tensor, radii: torch.Tensor, width: int, height: int) -> None:
        n = means2d_grad.shape[0]
        self._fit(n, means2d_grad.device)
        seen = (radii > 0).all(dim=-1)
        g = means2d_grad.detach() * torch.tensor([width / 2.0, height / 2.0], device=means2d_grad.device)
        self.grad_sum[seen] += g[seen].norm(dim=-1)
        self.count[seen] += 1
        self.max_radius = torch.maximum(self.max_radius, radii.max(dim=-1).values.float())

    def extend(self, n_new: int) -> None:
        """New Gaussians were appended (by propagation): they start with empty statistics."""
        if self.grad_sum.shape[0] == 0:
            return
        z = torch.zeros(n_new, device=self.grad_sum.device)
        self.grad_sum = torch.cat([self.grad_sum, z])
        self.count = torch.cat([self.count, z])
        self.max_radius = torch.cat([self.max_radius, z])

    def step(self, it: int, gaussians: Gaussians, optimizer, generator: torch.Generator) -> dict:
        """Densify / prune / reset when iteration ``it`` (1-based) calls for it; returns counts."""
        cfg = self.cfg
        out = {}
        if cfg.start_iter < it <= cfg.stop_iter and it % cfg.interval == 0:
            out = self.densify_and_prune(gaussians, optimizer, generator, prune_big=True)
        if cfg.reset_interval and it % cfg.reset_interval == 0 and it <= cfg.stop_iter:
            self.reset_opacity(gaussians, optimizer)
            out["reset"] = True
        return out

    @torch.no_grad()
    def densify_and_prune(self, g: Gaussians, optimizer, generator: torch.Generator, *, prune_big: bool) -> dict:
        cfg = self.cfg
        n = len(g)
        dev = g.means.device
        self._fit(n, dev)
        grad = self.grad_sum / self.count.clamp_min(1)
        high = grad >= cfg.grad_threshold
        big = g.scales.max(dim=-1).values > cfg.clone_scale_ratio * self.extent
        room = max(0, cfg.max_gaussians - n)
        clone = high & ~big
        split = high & big
        # respect the budget: keep the highest gradients
        if int(clone.sum() + split.sum()) > room:
            order = torch.argsort(torch.where(high, grad, torch.full_like(grad, -1.0)), descending=True)
            allowed = torch.zeros(n, dtype=torch.bool, device=dev)
            allowed[order[:room]] = True
            clone &= allowed
            split &= allowed
        extra = {k: [] for k in PARAM_NAMES}
        for k in PARAM_NAMES:
            extra[k].append(getattr(g, k).data[clone])
        # split: two children sampled from the parent, scales shrunk; the parent is removed
        if split.any():
            s = g.scales[split]
            R = quat_to_rotmat(g.quats[split])
            for _ in range(2):
                z = torch.randn(s.shape, generator=generator, device=generator.device).to(dev) * s
                extra["means"].append(g.means[split] + (R @ z[..., None])[..., 0])
                extra["log_scales"].append(torch.log(s / cfg.split_factor))
                for k in ("quats", "opacity_logits", "sh_dc", "sh_rest"):
                    extra[k].append(getattr(g, k).data[split])
        extra = {k: torch.cat(v) for k, v in extra.items()}
        prune = (g.opacities < cfg.prune_opacity) | split
        if prune_big:
            prune |= g.scales.max(dim=-1).values > cfg.prune_scale_ratio * self.extent
        keep = ~prune
        replace_parameters(g, optimizer, keep, extra)
        self._zeros(len(g), dev)
        return {"cloned": int(clone.sum()), "split": int(split.sum()), "pruned": int((prune & ~split).sum()),
                "n": len(g)}

    @torch.no_grad()
    def reset_opacity(self, g: Gaussians, optimizer) -> None:
        o = torch.clamp(g.opacities, max=self.cfg.reset_opacity)
        g.opacity_logits.data.copy_(torch.log(o / (1 - o)))
        state = optimizer.state.get(g.opacity_logits)
        if state:
            for key, value in state.items():
                if isinstance(value, torch.Tensor) and value.shape == g.opacity_logits.shape:
                    value.zero_()

    def state_dict(self) -> dict:
        return {"grad_sum": self.grad_sum.clone(), "count": self.count.clone(), "max_radius": self.max_radius.clone()}

    def load_state_dict(self, d: dict) -> None:
        self.grad_sum, self.count, self.max_radius = d["grad_sum"].clone(), d["count"].clone(), d["max_radius"].clone()
