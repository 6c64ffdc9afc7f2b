"""LightningCLI entry point shared by ``train/treeseg.py`` and ``gsrecon train-treeseg``."""

from __future__ import annotations

from gsrecon.core.runtime import configure_threads
from gsrecon.seg.data import PointLabeller
from gsrecon.seg.lightning import TreeSegDataModule, TreeSegModule


def cli_main(args: list[str] | None = None, point_labeller: PointLabeller | None = None):
    """LightningCLI over :class:`TreeSegModule` and :class:`TreeSegDataModule`; ``point_labeller`` makes
    labels from point clouds (the entry points give :func:`gsrecon.geom.canopy.canopy_labels`)."""
    import torch  # noqa: F401  (threads are applied to torch once it is loaded)
    from lightning.pytorch.cli import LightningCLI

    configure_threads()
    TreeSegDataModule.point_labeller = staticmethod(point_labeller) if point_labeller else None
    return LightningCLI(TreeSegModule, TreeSegDataModule, seed_everything_default=0, args=args,
                        save_config_kwargs={"overwrite": True})
