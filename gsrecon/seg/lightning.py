"""Lightning wrappers: the tree-segmentation module (loss, metrics, TensorBoard images) and
the data module. ``python train/treeseg.py fit --config configs/treeseg.yaml`` runs them."""

from __future__ import annotations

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
from gsrecon.seg.data import TileDataset, discover, split_tiles
from gsrecon.seg.losses import dice_bce_loss
from gsrecon.seg.model import UNet, UNetConfig


class TreeSegModule(L.LightningModule):
    def __init__(self, base_channels: int = 16, depth: int = 4, separable: bool = True, layer_norm: bool = True,
                 reduce_1x1: bool = True, lr: float = 2e-3, weight_decay: float = 1e-4, dice_weight: float = 1.0,
                 bce_weight: float = 0.5, image_every_n_epochs: int = 5):
        super().__init__()
        self.save_hyperparameters()
        self.cfg = UNetConfig(3, base_channels, depth, separable, layer_norm, reduce_1x1)
        self.net = UNet(self.cfg)
        metrics = lambda: torchmetrics.MetricCollection({  # noqa: E731
            "acc": BinaryAccuracy(), "dice": BinaryF1Score(), "iou": BinaryJaccardIndex()})
        self.train_metrics = metrics()
        self.val_metrics = metrics()
        self.val_auc = torchmetrics.MetricCollection({"roc_auc": BinaryAUROC(thresholds=200),
                                                      "pr_auc": BinaryAveragePrecision(thresholds=200)})
        self._val_example = None

    def forward(self, x):
        return self.net(x)

    def _step(self, batch, metrics, stage: str):
        x, y = batch
        logits = self(x)
        loss = dice_bce_loss(logits, y, self.hparams.dice_weight, self.hparams.bce_weight)
        prob = torch.sigmoid(logits)
        metrics.update(prob.flatten(), y.flatten().long())
        self.log(f"{stage}/loss", loss, prog_bar=True, on_step=stage == "train", on_epoch=True, batch_size=len(x))
        return loss, prob

    def training_step(self, batch, batch_idx):
        loss, _ = self._step(batch, self.train_metrics, "train")
        return loss

    def on_train_epoch_end(self):
        self.log_dict({f"train/{k}": v for k, v in self.train_metrics.compute().items()})
        self.train_metrics.reset()
        dl = self.trainer.train_dataloader
        if dl is not None and hasattr(dl.dataset, "epoch"):
            dl.dataset.epoch = self.current_epoch + 1  # new augmentations next epoch, still seeded

    def validation_step(self, batch, batch_idx):
        loss, prob = self._step(batch, self.val_metrics, "val")
        # ROC/PR AUC on every 7th pixel: binned curves over all pixels cost O(pixels x thresholds)
        self.val_auc.update(prob.flatten()[::7], batch[1].flatten()[::7].long())
        if batch_idx == 0:
            self._val_example = (batch[0][:4].detach().cpu(), batch[1][:4].detach().cpu(), prob[:4].detach().cpu())

    def on_validation_epoch_end(self):
        out = {f"val/{k}": v for k, v in self.val_metrics.compute().items()}
        out.update({f"val/{k}": v for k, v in self.val_auc.compute().items()})
        self.log_dict(out, prog_bar=True)
        self.val_metrics.reset()
        self.val_auc.reset()
        every = self.hparams.image_every_n_epochs
        logger = self.logger
        if self._val_example is not None and every and self.current_epoch % every == 0 and \
                hasattr(getattr(logger, "experiment", None), "add_image"):
            import torchvision

            x, y, p = self._val_example
            rows = [torch.cat([x[i], y[i].expand(3, -1, -1), p[i].expand(3, -1, -1)], dim=2) for i in range(len(x))]
            grid = torchvision.utils.make_grid(torch.stack(rows), nrow=1)
            logger.experiment.add_image("val/image_label_prediction", grid, self.current_epoch)

    def configure_optimizers(self):
        opt = torch.optim.AdamW(self.parameters(), lr=self.hparams.lr, weight_decay=self.hparams.weight_decay)
        steps = self.trainer.estimated_stepping_batches
        sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=self.hparams.lr, total_steps=max(1, int(steps)))
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}


class TreeSegDataModule(L.LightningDataModule):
    def __init__(self, roots: list[str], tile_px: int = 256, stride_px: int = 192, val_fraction: float = 0.2,
                 batch_size: int = 8, num_workers: int = 0, augment: bool = True, seed: int = 0,
                 max_train_tiles: int = 0):
        super().__init__()
        self.save_hyperparameters()

    def setup(self, stage=None):
        h = self.hparams
        if not h.roots:
            raise InputDataError("treeseg data: no roots given")
        images = [im for r in h.roots for im in discover(r)]
        train, val = split_tiles(images, h.tile_px, h.stride_px, h.val_fraction)
        if not train or not val:
            raise InputDataError(f"treeseg data: {len(train)} training and {len(val)} validation tiles of "
                                 f"{h.tile_px} px; images too small for the tile size or val_fraction")
        if h.max_train_tiles and len(train) > h.max_train_tiles:
            g = torch.Generator().manual_seed(h.seed)
            train = [train[i] for i in torch.randperm(len(train), generator=g)[: h.max_train_tiles].tolist()]
        self.train_set = TileDataset(images, train, h.tile_px, h.augment, h.seed)
        self.val_set = TileDataset(images, val, h.tile_px, False, h.seed)

    def train_dataloader(self):
        return torch.utils.data.DataLoader(self.train_set, batch_size=self.hparams.batch_size, shuffle=True,
                                           num_workers=self.hparams.num_workers,
                                           generator=torch.Generator().manual_seed(self.hparams.seed))

    def val_dataloader(self):
        return torch.utils.data.DataLoader(self.val_set, batch_size=self.hparams.batch_size,
                                           num_workers=self.hparams.num_workers)
