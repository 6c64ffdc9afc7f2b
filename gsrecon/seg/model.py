"""The enhanced U-Net of the orthophoto paper (section 2.2, Fig. 11), and the plain U-Net.

Enhancements, each a flag so the plain U-Net is the same code with the flags off:

1. ``layer_norm``: layer normalisation after every convolution, over the channels at each
   pixel — what Keras' ``LayerNormalization()`` (axis -1) does on an NHWC conv output. The
   plain U-Net uses BatchNorm there.
2. ``separable``: depthwise 3x3 + pointwise 1x1 convolutions instead of full 3x3 ones.
3. Dice loss (see :mod:`gsrecon.seg.losses`).
4. ``reduce_1x1``: in the up-sampling path a 1x1 convolution halves the concatenated channels
   ahead of the convolution block (the plain U-Net convolves the full concatenation). It is computed
   as the sum of the 1x1 convolution of the coarse input, upsampled, and that of the skip
   (:func:`up_and_reduce`): the convolution has no bias and bilinear upsampling is linear per
   channel, so the two commute. The upsampling then runs on half the channels and nothing is
   concatenated: ONNX Runtime runs the model about 1.1x faster on CPU for the same result
   (`tools/bench_treeseg_graph.py`);
   :func:`up_and_reduce_reference` is the literal form.

For inference, :func:`fold_centring` folds each LayerNorm's channel centring into the convolution
that precedes it, and :func:`fold_scale` moves its per-channel scale into the convolutions downstream
(the ONNX export does both).

Input height and width must be multiples of 2**depth (the tiled inference pads to that).
"""

from __future__ import annotations

import copy
import dataclasses

import torch
from torch import nn
from torch.nn import functional as F


@dataclasses.dataclass(frozen=True)
class UNetConfig:
    in_channels: int = 3
    base_channels: int = 16
    depth: int = 4
    separable: bool = True
    layer_norm: bool = True
    reduce_1x1: bool = True

    @classmethod
    def plain(cls, **kw) -> "UNetConfig":
        return cls(separable=False, layer_norm=False, reduce_1x1=False, **kw)


class ChannelLayerNorm(nn.Module):
    """LayerNorm over channels at every pixel of an NCHW tensor (learned scale and shift per channel)."""

    def __init__(self, channels: int, eps: float = 1e-5):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(channels))
        self.bias = nn.Parameter(torch.zeros(channels))
        self.eps = eps

    def forward(self, x):
        mean = x.mean(dim=1, keepdim=True)
        var = (x - mean).pow(2).mean(dim=1, keepdim=True)
        x = (x - mean) * torch.rsqrt(var + self.eps)
        return x * self.weight[None, :, None, None] + self.bias[None, :, None, None]


class CentredChannelLayerNorm(nn.Module):
    """:class:`ChannelLayerNorm` of an input whose channel mean is already zero at every pixel (see
    :func:`fold_centring`): ``x * rsqrt(mean_c(x^2) + eps) * weight + bias``."""

    def __init__(self, norm: ChannelLayerNorm):
        super().__init__()
        self.weight = nn.Parameter(norm.weight.detach().clone())
        self.bias = nn.Parameter(norm.bias.detach().clone())
        self.eps = norm.eps

    def forward(self, x):
        x = x * torch.rsqrt(x.pow(2).mean(dim=1, keepdim=True) + self.eps)
        return x * self.weight[None, :, None, None] + self.bias[None, :, None, None]


def fold_centring(model: "UNet") -> "UNet":
    """A copy of ``model`` that computes the same function with each LayerNorm's channel centring folded
    into the bias-free convolution that precedes it: the channel mean of ``conv(x, W)`` is ``conv(x, mean_c W)``,
    so ``conv(x, W - mean_c W)`` is already centred, and the LayerNorm only scales
    (:class:`CentredChannelLayerNorm`). Two element-wise passes and a reduction fewer per LayerNorm: ONNX
    Runtime runs the exported model about 1.1x faster on CPU
    (`tools/bench_treeseg_graph.py`). For inference (the ONNX export); train the original.
    """
    model = copy.deepcopy(model).eval()
    for seq in model.modules():
        if not isinstance(seq, nn.Sequential):
            continue
        kids = list(seq.children())
        for i, norm in enumerate(kids):
            if not isinstance(norm, ChannelLayerNorm):
                continue
            prev = kids[i - 1] if i else None
            conv = prev[-1] if isinstance(prev, nn.Sequential) else prev
            if not isinstance(conv, nn.Conv2d) or conv.bias is not None or conv.out_channels != norm.weight.numel():
                raise ValueError("a LayerNorm not preceded by a bias-free convolution: its centring cannot be folded")
            with torch.no_grad():
                conv.weight -= conv.weight.mean(dim=0, keepdim=True)
            seq[i] = CentredChannelLayerNorm(norm)
    return model


class ShiftedChannelLayerNorm(nn.Module):
    """:class:`CentredChannelLayerNorm` whose per-channel scale lives in the convolutions downstream (see
    :func:`fold_scale`): ``x * rsqrt(mean_c(x^2) + eps) + shift``."""

    def __init__(self, eps: float, shift: torch.Tensor):
        super().__init__()
        self.shift = nn.Parameter(shift.detach().clone())
        self.eps = eps

    def forward(self, x):
        return x * torch.rsqrt(x.pow(2).mean(dim=1, keepdim=True) + self.eps) + self.shift[None, :, None, None]


def fold_scale(model: "UNet") -> "UNet":
    """A copy of a centring-folded ``model`` (:func:`fold_centring`) that computes the same function with
    each LayerNorm's per-channel scale ``g`` moved past its ReLU into the convolutions that read it.

    ``relu(g z + b) = |g| relu(sign(g) z + b / |g|)`` for ``g != 0``; ``sign(g)`` goes into the rows of the
    convolution that feeds the LayerNorm (the LayerNorm of a centred input only divides by the root mean
    square, which a sign does not change), and ``|g|`` into the input channels of every convolution the
    output reaches: through max pooling (which commutes with a positive scale), the skip and up-sampling
    halves of the 1x1 reductions (:func:`up_and_reduce`) and the head. One element-wise pass fewer per
    LayerNorm. Needs ``reduce_1x1`` (the consumers above) and no zero scale; for inference."""
    if not model.cfg.layer_norm or not model.cfg.reduce_1x1:
        raise ValueError("fold_scale needs a model with layer_norm and reduce_1x1")
    model = copy.deepcopy(model).eval()
    ch = [model.cfg.base_channels * 2**i for i in range(model.cfg.depth + 1)]
    depth = model.cfg.depth

    def scale_inputs(conv: nn.Conv2d, a: torch.Tensor, first: int = 0):
        w = conv.weight
        if conv.groups == conv.in_channels and conv.groups > 1:       # depthwise: one input channel per row
            w.mul_(a[:, None, None, None])
        else:
            w[:, first:first + len(a)].mul_(a[None, :, None, None])

    def take_scale(block: nn.Sequential, i: int) -> torch.Tensor:
        norm = block[i]
        if not isinstance(norm, CentredChannelLayerNorm):
            raise ValueError("fold_scale needs the centring folded first (fold_centring)")
        g = norm.weight.detach()
        if bool((g.abs() <= 1e-6 * g.abs().max()).any()):
            raise ValueError("a LayerNorm with a zero scale: its scale cannot be moved downstream")
        conv = block[i - 1][-1] if isinstance(block[i - 1], nn.Sequential) else block[i - 1]
        conv.weight.mul_(torch.sign(g)[:, None, None, None])
        block[i] = ShiftedChannelLayerNorm(norm.eps, norm.bias.detach() / g.abs())
        return g.abs()

    def first_conv(conv: nn.Module) -> nn.Conv2d:
        return conv[0] if isinstance(conv, nn.Sequential) else conv

    with torch.no_grad():
        outputs = []                                    # |g| of each block's last LayerNorm
        for block in list(model.down) + list(model.dec):
            scale_inputs(first_conv(block[3]), take_scale(block, 1))
            outputs.append(take_scale(block, 4))
        down, dec = outputs[:depth + 1], outputs[depth + 1:]
        for i in range(depth):                          # down[i]: max-pooled into down[i + 1], and the skip
            scale_inputs(first_conv(model.down[i + 1][0]), down[i])
            scale_inputs(model.reduce[depth - 1 - i], down[i], first=ch[i + 1])
        scale_inputs(model.reduce[0], down[depth])      # the bottleneck, up-sampled into the first level
        for j in range(depth - 1):                      # dec[j], up-sampled into the next level
            scale_inputs(model.reduce[j + 1], dec[j])
        scale_inputs(model.head, dec[depth - 1])
    return model


def _upsample(x: torch.Tensor) -> torch.Tensor:
    return F.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=False)


def up_and_reduce(x: torch.Tensor, skip: torch.Tensor, red: nn.Conv2d) -> torch.Tensor:
    """``red(cat[upsample(x), skip])`` as ``upsample(red_x(x)) + red_skip(skip)`` (``red``: 1x1, no bias)."""
    w = red.weight
    n = x.shape[1]
    return _upsample(F.conv2d(x, w[:, :n])) + F.conv2d(skip, w[:, n:])


def up_and_reduce_reference(x: torch.Tensor, skip: torch.Tensor, red: nn.Conv2d) -> torch.Tensor:
    """The literal form of :func:`up_and_reduce`."""
    return red(torch.cat([_upsample(x), skip], dim=1))


def _conv(cin: int, cout: int, cfg: UNetConfig) -> nn.Module:
    if cfg.separable:
        return nn.Sequential(nn.Conv2d(cin, cin, 3, padding=1, groups=cin, bias=False),
                             nn.Conv2d(cin, cout, 1, bias=False))
    return nn.Conv2d(cin, cout, 3, padding=1, bias=False)


def _block(cin: int, cout: int, cfg: UNetConfig) -> nn.Module:
    norm = (lambda c: ChannelLayerNorm(c)) if cfg.layer_norm else (lambda c: nn.BatchNorm2d(c))
    return nn.Sequential(_conv(cin, cout, cfg), norm(cout), nn.ReLU(inplace=True),
                         _conv(cout, cout, cfg), norm(cout), nn.ReLU(inplace=True))


class UNet(nn.Module):
    def __init__(self, cfg: UNetConfig = UNetConfig()):
        super().__init__()
        self.cfg = cfg
        ch = [cfg.base_channels * 2**i for i in range(cfg.depth + 1)]
        self.down = nn.ModuleList([_block(cfg.in_channels, ch[0], cfg)] +
                                  [_block(ch[i], ch[i + 1], cfg) for i in range(cfg.depth)])
        self.up = nn.ModuleList()
        self.reduce = nn.ModuleList()
        self.dec = nn.ModuleList()
        for i in reversed(range(cfg.depth)):
            if cfg.reduce_1x1:
                self.up.append(nn.Identity())                                    # bilinear upsampling
                self.reduce.append(nn.Conv2d(ch[i + 1] + ch[i], ch[i], 1, bias=False))
                self.dec.append(_block(ch[i], ch[i], cfg))
            else:
                self.up.append(nn.ConvTranspose2d(ch[i + 1], ch[i], 2, stride=2))
                self.reduce.append(nn.Identity())
                self.dec.append(_block(2 * ch[i], ch[i], cfg))
        self.head = nn.Conv2d(ch[0], 1, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """[B, C, H, W] (H, W multiples of 2**depth) -> logits [B, 1, H, W]."""
        return self.forward_with(x, up_and_reduce)

    def forward_with(self, x: torch.Tensor, merge) -> torch.Tensor:
        """:meth:`forward`, ``merge`` joining the coarse features and the skip where ``reduce_1x1`` is set."""
        skips = []
        for i, block in enumerate(self.down):
            x = block(x if i == 0 else F.max_pool2d(x, 2))
            skips.append(x)
        x = skips.pop()
        for up, red, dec in zip(self.up, self.reduce, self.dec):
            skip = skips.pop()
            if self.cfg.reduce_1x1:
                x = merge(x, skip, red)
            else:
                x = torch.cat([up(x), skip], dim=1)
            x = dec(x)
        return self.head(x)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def count_flops(model: nn.Module, height: int, width: int) -> int:
    """Multiply-accumulates of the convolutions for one [1, C, H, W] input (hooks; others ignored)."""
    total = 0

    def hook(m, inp, out):
        nonlocal total
        k = m.kernel_size[0] * m.kernel_size[1] * (m.in_channels // m.groups)
        total += out.numel() * k

    hs = [m.register_forward_hook(hook) for m in model.modules() if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d))]
    with torch.no_grad():
        model.eval()(torch.zeros(1, model.cfg.in_channels, height, width))
    for h in hs:
        h.remove()
    return total
