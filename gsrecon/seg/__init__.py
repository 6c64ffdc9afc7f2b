"""Tree segmentation on orthophotos: the enhanced U-Net, Lightning training, ONNX export, tiled inference."""

from gsrecon.seg.losses import dice_bce_loss, soft_dice_loss
from gsrecon.seg.model import UNet, UNetConfig

__all__ = ["UNet", "UNetConfig", "dice_bce_loss", "soft_dice_loss"]
