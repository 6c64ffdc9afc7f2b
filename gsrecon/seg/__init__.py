"""Tree segmentation on orthophotos: the enhanced U-Net, Lightning training, ONNX export, tiled inference.

The names below are imported when first used (:func:`gsrecon.core.lazy.package_face`): the segment
stage's config (:mod:`gsrecon.seg.config`) is read without torch.
"""

from gsrecon.core.lazy import package_face

__all__ = ["UNet", "UNetConfig", "dice_bce_loss", "soft_dice_loss"]
__getattr__, __dir__ = package_face(__name__, {
    "UNet": "model", "UNetConfig": "model", "dice_bce_loss": "losses", "soft_dice_loss": "losses"})
