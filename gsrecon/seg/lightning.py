"""Lightning wrappers: the tree-segmentation module (loss, metrics, TensorBoard images) and
the data module. ``python train/treeseg.py fit --config configs/treeseg.yaml`` runs them; with
``--model.init_from models/treeseg-synth.pt`` training starts from those weights (fine-tuning)."""

from __future__ import annotations

from typing import Literal

import lightning as L
import torch
import torchmetrics
from torchmetrics.classification import (
    BinaryAccuracy,
    BinaryAUROC,
    BinaryAveragePrecision,
    BinaryF1Score,
    BinaryJaccardIndex,
)

from gsrecon.core.errors import InputDataError
from gsrecon.seg.data import PointLabeller, TileDataset, discover, load_pair, resample_to, split_tiles
from gsrecon.seg.export import load_checkpoint
from gsrecon.seg.losses import dice_bce_loss
from gsrecon.seg.model import UNet, UNetConfig


def _metrics():
    return torchmetrics.MetricCollection({"acc": BinaryAccuracy(), "dice": BinaryF1Score(),
                                          "iou": BinaryJaccardIndex()})


class TreeSegModule(L.LightningModule):
    """The U-Net, its loss and metrics. ``gsd_m`` is the ground sample distance it is trained at (recorded
    in the checkpoint and the ONNX metadata; ``gsrecon segment`` resamples to it); ``init_from`` a
    checkpoint whose weights it starts from. Validation loader 0 logs ``val/…`` (the real pairs where there
    are any), loader 1 ``val_synth/…``."""

    def __init__(self, base_channels: int = 16, depth: int = 4, separable: bool = True, layer_norm: bool = True,
                 reduce_1x1: bool = True, lr: float = 2e-3, weight_decay: float = 1e-4, dice_weight: float = 1.0,
                 bce_weight: float = 0.5, image_every_n_epochs: int = 5, gsd_m: float | None = None,
                 init_from: str | None = None):
        super().__init__()
        self.save_hyperparameters()
        self.cfg = UNetConfig(3, base_channels, depth, separable, layer_norm, reduce_1x1)
        self.net = UNet(self.cfg)
        if init_from:
            start = load_checkpoint(init_from)
            if start.cfg != self.cfg:
                raise InputDataError(f"{init_from}: its network ({start.cfg}) is not this one ({self.cfg})")
            self.net.load_state_dict(start.state_dict())
        self.train_metrics = _metrics()
        self.val_metrics = torch.nn.ModuleList([_metrics(), _metrics()])
        self.val_auc = torchmetrics.MetricCollection({"roc_auc": BinaryAUROC(thresholds=200),
                                                      "pr_auc": BinaryAveragePrecision(thresholds=200)})
        self._val_example = None
        self._val_used = set()

    def forward(self, x):
        return self.net(x)

    def _step(self, batch, metrics, name: str):
        x, target = batch
        y, w = target[:, :1], target[:, 1:]
        logits = self(x)
        loss = dice_bce_loss(logits, y, self.hparams.dice_weight, self.hparams.bce_weight, weight=w)
        prob = torch.sigmoid(logits)
        keep = w.flatten() > 0
        metrics.update(prob.flatten()[keep], y.flatten()[keep].long())
        self.log(f"{name}/loss", loss, prog_bar=name == "train", on_step=name == "train", on_epoch=True,
                 batch_size=len(x), add_dataloader_idx=False)
        return loss, prob, keep

    def training_step(self, batch, batch_idx):
        loss, _, _ = self._step(batch, self.train_metrics, "train")
        return loss

    def on_train_epoch_end(self):
        self.log_dict({f"train/{k}": v for k, v in self.train_metrics.compute().items()})
        self.train_metrics.reset()
        dl = self.trainer.train_dataloader
        if dl is not None and hasattr(dl.dataset, "epoch"):
            dl.dataset.epoch = self.current_epoch + 1  # new augmentations next epoch, still seeded

    def validation_step(self, batch, batch_idx, dataloader_idx: int = 0):
        name = ("val", "val_synth")[dataloader_idx]
        self._val_used.add(dataloader_idx)
        loss, prob, keep = self._step(batch, self.val_metrics[dataloader_idx], name)
        if dataloader_idx == 0:
            # ROC/PR AUC on every 7th pixel: binned curves over all pixels cost O(pixels x thresholds)
            self.val_auc.update(prob.flatten()[keep][::7], batch[1][:, :1].flatten()[keep][::7].long())
            if batch_idx == 0:
                self._val_example = (batch[0][:4].detach().cpu(), batch[1][:4, :1].detach().cpu(),
                                     prob[:4].detach().cpu())

    def on_validation_epoch_end(self):
        out = {}
        for i in sorted(self._val_used):
            name = ("val", "val_synth")[i]
            out.update({f"{name}/{k}": v for k, v in self.val_metrics[i].compute().items()})
            self.val_metrics[i].reset()
        out.update({f"val/{k}": v for k, v in self.val_auc.compute().items()})
        self.log_dict(out, prog_bar=True, add_dataloader_idx=False)
        self._val_used = set()
        self.val_auc.reset()
        every = self.hparams.image_every_n_epochs
        logger = self.logger
        if self._val_example is not None and every and self.current_epoch % every == 0 and \
                hasattr(getattr(logger, "experiment", None), "add_image"):
            x, y, p = self._val_example
            rows = [torch.cat([x[i], y[i].expand(3, -1, -1), p[i].expand(3, -1, -1)], dim=2) for i in range(len(x))]
            grid = torch.cat(rows, dim=1)  # one example a row: image | label | prediction
            logger.experiment.add_image("val/image_label_prediction", grid, self.current_epoch)

    def configure_optimizers(self):
        opt = torch.optim.AdamW(self.parameters(), lr=self.hparams.lr, weight_decay=self.hparams.weight_decay)
        steps = self.trainer.estimated_stepping_batches
        sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=self.hparams.lr, total_steps=max(1, int(steps)))
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}


class TreeSegDataModule(L.LightningDataModule):
    """Training and validation tiles from ``roots`` (synthetic towns, image/mask folders) and ``pairs``
    (a user's orthophotos and labels: ``{"image": ..., "label": ..., "bands": [1, 2, 3]?, "train_only": bool?}``;
    :mod:`gsrecon.seg.data`).

    ``gsd_m``: every image resampled to this GSD (None: as they are). ``real_fraction``: with both kinds,
    the share of training tiles drawn from the pairs (0: in proportion to their tile counts). ``epoch_tiles``:
    tiles per epoch, drawn with replacement (0: each tile once, shuffled). Validation: the pairs' tiles where there are pairs (loader 0),
    the roots' tiles as loader 1 (loader 0 without pairs). ``photometric="real"`` adds the augmentations real
    imagery needs (:func:`gsrecon.seg.data.photometric_real`); ``scale_range`` is the GSD jitter."""

    point_labeller: PointLabeller | None = None     # set by the entry points (gsrecon.seg.train.cli_main)

    def __init__(self, roots: list[str] | None = None, pairs: list[dict] | None = None, tile_px: int = 256,
                 stride_px: int = 192, val_fraction: float = 0.2, batch_size: int = 8, num_workers: int = 0,
                 augment: bool = True, seed: int = 0, max_train_tiles: int = 0, gsd_m: float | None = None,
                 split: Literal["columns", "blocks"] = "columns", block_px: int | None = None,
                 real_fraction: float = 0.0, epoch_tiles: int = 0, photometric: Literal["basic", "real"] = "basic",
                 scale_range: tuple[float, float] = (0.8, 1.25)):
        super().__init__()
        self.save_hyperparameters()
        self._loaded = self._images()    # bad data fails here, before a trainer writes anything

    def _images(self):
        h = self.hparams
        synth = [im for r in (h.roots or []) for im in discover(r)]
        real = []
        for p in h.pairs or []:
            if not isinstance(p, dict) or "image" not in p or "label" not in p:
                raise InputDataError(f"treeseg data: a pair is {{image: ORTHO, label: MASK|POLYGONS|CLOUD}}, got {p!r}")
            bands = tuple(p["bands"]) if p.get("bands") else None
            real.append(load_pair(p["image"], p["label"], bands=bands, point_labeller=self.point_labeller,
                                  train_only=bool(p.get("train_only", False))))
        if not synth and not real:
            raise InputDataError("treeseg data: no roots and no pairs given (an empty label set)")
        if not any(int(im.mask.sum()) for im in synth + real):
            raise InputDataError("treeseg data: no label marks a single tree pixel (an empty label set)")
        if h.gsd_m:
            synth = [resample_to(im, h.gsd_m) for im in synth]
            real = [resample_to(im, h.gsd_m) for im in real]
        return synth, real

    def setup(self, stage=None):
        h = self.hparams
        synth, real = self._loaded
        images = real + synth
        train, val = split_tiles(images, h.tile_px, h.stride_px, h.val_fraction, h.split, h.block_px)
        if not train or not val:
            raise InputDataError(f"treeseg data: {len(train)} training and {len(val)} validation tiles of "
                                 f"{h.tile_px} px; images too small for the tile size or val_fraction")
        if h.max_train_tiles and len(train) > h.max_train_tiles:
            g = torch.Generator().manual_seed(h.seed)
            train = [train[i] for i in torch.randperm(len(train), generator=g)[: h.max_train_tiles].tolist()]
        n_real = len(real)
        self.weights = None
        if h.real_fraction and real and synth:
            is_real = torch.tensor([k < n_real for k, _, _ in train])
            if is_real.all() or not is_real.any():
                raise InputDataError("treeseg data: real_fraction needs training tiles of both kinds")
            f = float(h.real_fraction)
            self.weights = torch.where(is_real, f / is_real.sum(), (1 - f) / (~is_real).sum()).double()
        kw = dict(photometric=h.photometric, scale_range=tuple(h.scale_range))
        self.train_set = TileDataset(images, train, h.tile_px, h.augment, h.seed, **kw)
        val_real = [t for t in val if t[0] < n_real]
        val_synth = [t for t in val if t[0] >= n_real]
        self.val_sets = [TileDataset(images, v, h.tile_px, False, h.seed) for v in (val_real, val_synth) if v]

    def train_dataloader(self):
        h = self.hparams
        g = torch.Generator().manual_seed(h.seed)
        if self.weights is not None or h.epoch_tiles:
            n = h.epoch_tiles or len(self.train_set)
            w = self.weights if self.weights is not None else torch.ones(len(self.train_set), dtype=torch.double)
            sampler = torch.utils.data.WeightedRandomSampler(w, n, replacement=True, generator=g)
            return torch.utils.data.DataLoader(self.train_set, batch_size=h.batch_size, sampler=sampler,
                                               num_workers=h.num_workers)
        return torch.utils.data.DataLoader(self.train_set, batch_size=h.batch_size, shuffle=True,
                                           num_workers=h.num_workers, generator=g)

    def val_dataloader(self):
        return [torch.utils.data.DataLoader(v, batch_size=self.hparams.batch_size, num_workers=self.hparams.num_workers)
                for v in self.val_sets]
