"""The image encoder shared by the SAC actor and critics.

A conv stack (``kernel_sizes``/``strides`` per layer, ``channels`` filters, ReLU), a pool, then
Linear → LayerNorm → tanh to a ``features_dim`` vector in (-1, 1). The flatten size is computed from
the image shape, so any resolution works whose conv maps keep the positions the pool needs (``POOL_POSITIONS``).

Pools (``pool``):
- ``flatten``: every position of every map into the linear layer (DrQ / SAC-AE). Its 8 192 × 50 weights can
  tell one training episode from another, and on the yaw they do: see ``benchmarks/RESULTS.md``.
- ``keypoints``: each camera's images go through convolutions of their own (grouped convs, ``image_groups``
  groups of input channels), and each final map is reduced to the moments of its spatial softmax: the mean
  position (x, y) and the covariance (xx, xy, yy) in image coordinates in [-1, 1] (Levine et al. 2016's
  feature points, plus the second moments). An elongated blob's covariance carries its orientation with the
  half-turn symmetry of a grasp, and positions generalise across object placements by construction.

Input: uint8 images (B, C, H, W) with values 0..255 (for dqpipe: 3 cameras × (grey, depth), channel
first), or bf16 images of the same 0..255 values (exact in bf16; a buffer storing bf16 hands them over
without a conversion). The encoder divides by 255 itself (folded into the first conv's weights), so callers
pass the raw tensors from the buffer; fp32 images are taken to be in [0, 1]. Images already in channels_last memory order (as
``CompactDictReplayBuffer`` returns them) are converted to the compute dtype in one cheap elementwise
copy; channel-first contiguous images need a layout-changing copy (several times slower on CPU).

Default layout (8×8 stride 4, then two 3×3 stride 1; Nature-DQN's first layer): at 84×84 it leaves
16×16 positions (as many as the previous DrQ-style (3×3 s2, s2, s1, s1) stack) but its first
activation map is 20×20 instead of 41×41, and that map's ReLU, ReLU-backward and the first conv's
backward dominated the update (timings: ``benchmarks/RESULTS.md``).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch as th
from torch import nn
from torch.nn import functional as F

DEFAULT_KERNEL_SIZES = (8, 3, 3)
DEFAULT_STRIDES = (4, 1, 1)
POOL_POSITIONS = {"flatten": 1, "keypoints": 3}
"""The conv-map positions a side each pool needs: a spatial softmax over fewer than 3 says nothing of where."""
POOLS = tuple(POOL_POSITIONS)
MOMENTS_PER_MAP = 5  # mean x, y; covariance xx, xy, yy


def conv_output_hw(
    height: int, width: int, strides: Sequence[int], kernel_size: int | Sequence[int] = 3
) -> tuple[int, int]:
    """(height, width) in pixels after unpadded convolutions with ``strides`` and ``kernel_size``
    (one int for every layer, or one per layer)."""
    kernels = [kernel_size] * len(strides) if isinstance(kernel_size, int) else list(kernel_size)
    for kernel, stride in zip(kernels, strides, strict=True):
        height = (height - kernel) // stride + 1
        width = (width - kernel) // stride + 1
    return height, width


def smallest_image(strides: Sequence[int], kernel_sizes: int | Sequence[int], pool: str) -> int:
    """The smallest square image (pixels a side) whose conv maps keep the positions ``pool`` needs
    (:data:`POOL_POSITIONS`)."""
    positions = POOL_POSITIONS[pool]
    size = 1
    while min(conv_output_hw(size, size, strides, kernel_sizes)) < positions:
        size += 1
    return size


class InputScaledConv2d(nn.Conv2d):
    """A Conv2d on ``input_scale · x``, with the scale folded into the weights (one tiny op instead of
    a full-resolution division of the images)."""

    def __init__(self, *args, input_scale: float = 1.0 / 255.0, **kwargs):
        super().__init__(*args, **kwargs)
        self.input_scale = input_scale

    def forward(self, x: th.Tensor) -> th.Tensor:
        return F.conv2d(x, self.weight * self.input_scale, self.bias, self.stride, self.padding, self.dilation,
                        self.groups)


class SpatialMoments(nn.Module):
    """(B, C, H, W) maps → (B, 5C): per map, the mean (x, y) and covariance (xx, xy, yy) of its spatial softmax
    (a learned temperature per map), in image coordinates from -1 (left, top) to 1 (right, bottom)."""

    def __init__(self, channels: int, height: int, width: int):
        super().__init__()
        ys, xs = th.meshgrid(th.linspace(-1.0, 1.0, height), th.linspace(-1.0, 1.0, width), indexing="ij")
        self.register_buffer("grid", th.stack([xs.flatten(), ys.flatten()]), persistent=False)  # (2, HW)
        self.log_temperature = nn.Parameter(th.zeros(channels, 1))

    def forward(self, maps: th.Tensor) -> th.Tensor:
        weights = th.softmax(maps.flatten(2).float() / self.log_temperature.exp(), dim=-1)  # (B, C, HW)
        x, y = self.grid
        mean_x, mean_y = (weights * x).sum(-1), (weights * y).sum(-1)
        xx = (weights * x * x).sum(-1) - mean_x * mean_x
        xy = (weights * x * y).sum(-1) - mean_x * mean_y
        yy = (weights * y * y).sum(-1) - mean_y * mean_y
        return th.cat([mean_x, mean_y, xx, xy, yy], dim=1)


class ImageEncoder(nn.Module):
    """uint8 (B, C, H, W) images → (B, features_dim) features in (-1, 1).

    Args:
        image_shape: (C, H, W) of one observation's images.
        features_dim: length of the output feature vector.
        channels: filters in every conv layer.
        strides: one stride per conv layer.
        kernel_sizes: one square kernel size per conv layer (same length as ``strides``), or one int
            for all layers. Default (8, 3, 3) with strides (4, 1, 1): see the module docstring.
        channels_last: keep activations in NHWC memory order (faster oneDNN convolutions on CPU).
        pool: ``flatten`` or ``keypoints`` (see the module docstring).
        image_groups: with ``keypoints``, the number of images stacked along the channels (cameras), each with
            convolutions of its own; ``channels`` and the input channels must divide by it.
    """

    def __init__(
        self,
        image_shape: Sequence[int],
        features_dim: int = 50,
        channels: int = 32,
        strides: Sequence[int] = DEFAULT_STRIDES,
        channels_last: bool = True,
        kernel_sizes: int | Sequence[int] = DEFAULT_KERNEL_SIZES,
        pool: str = "flatten",
        image_groups: int = 1,
    ):
        super().__init__()
        in_channels, height, width = (int(v) for v in image_shape)
        strides = tuple(int(s) for s in strides)
        kernels = (int(kernel_sizes),) * len(strides) if isinstance(kernel_sizes, int) else tuple(kernel_sizes)
        if len(kernels) != len(strides):
            raise ValueError(
                f"encoder kernel_sizes {kernels} and strides {strides} must have one entry per conv layer"
            )
        if pool not in POOLS:
            raise ValueError(f"encoder pool must be one of {POOLS}, got {pool!r}")
        out_h, out_w = conv_output_hw(height, width, strides, kernels)
        positions = POOL_POSITIONS[pool]
        if min(out_h, out_w) < positions:
            raise ValueError(
                f"images of {height}x{width} px are too small for conv kernels {kernels} with strides {strides}: "
                f"{pool} needs conv maps of at least {positions}x{positions} positions, these leave {max(out_h, 0)}x{max(out_w, 0)}: "
                f"use images of at least {smallest_image(strides, kernels, pool)} px, fewer layers, smaller kernels or "
                "smaller strides"
            )
        groups = image_groups if pool == "keypoints" else 1
        if in_channels % groups or channels % groups:
            raise ValueError(f"{in_channels} image channels and {channels} filters must divide by the {groups} images")
        layers: list[nn.Module] = []
        for i, (kernel, stride) in enumerate(zip(kernels, strides)):
            # The first conv sees raw 0..255 pixel values and scales them by 1/255 through its weights.
            conv = InputScaledConv2d(in_channels, channels, kernel, stride=stride, groups=groups) if i == 0 else nn.Conv2d(
                channels, channels, kernel, stride=stride, groups=groups
            )
            layers += [conv, nn.ReLU(inplace=True)]
        if pool == "keypoints":
            layers.pop()  # the softmax reads the last conv's raw responses (Levine et al.)
        self.convs = nn.Sequential(*layers)
        self.moments = SpatialMoments(channels, out_h, out_w) if pool == "keypoints" else None
        self.flatten_dim = channels * (MOMENTS_PER_MAP if pool == "keypoints" else out_h * out_w)
        self.output_hw = (out_h, out_w)
        self.head = nn.Sequential(nn.Linear(self.flatten_dim, features_dim), nn.LayerNorm(features_dim), nn.Tanh())
        self.features_dim = features_dim
        self.image_shape = (in_channels, height, width)
        self.kernel_sizes, self.strides = kernels, strides
        self.channels_last = channels_last
        if channels_last:
            self.convs.to(memory_format=th.channels_last)

    def forward(self, images: th.Tensor, bf16: bool = False) -> th.Tensor:
        """Encode a batch of images.

        Args:
            images: (B, C, H, W) uint8 or bf16 (0..255), or another float dtype already in [0, 1]; any
                memory order, channels_last is the cheap one.
            bf16: run the convolutions and the linear layer under bf16 autocast (weights stay fp32);
                only ask for it where the device supports bf16 natively.
        Returns:
            fp32 (B, features_dim).
        """
        if images.dtype not in (th.uint8, th.bfloat16):
            images = images * 255.0  # the first conv expects 0..255
        # One copy: uint8 → compute dtype (integers 0..255 are exact in bf16) in the conv memory layout.
        dtype = th.bfloat16 if bf16 else th.float32
        if self.channels_last and images.is_contiguous(memory_format=th.channels_last):
            # Already NHWC in memory: a plain elementwise conversion of the NHWC view
            # (``.to(memory_format=channels_last)`` takes a slower path for the same copy).
            x = images.permute(0, 2, 3, 1).to(dtype).permute(0, 3, 1, 2)
        else:
            x = images.to(dtype=dtype, memory_format=th.channels_last if self.channels_last else th.contiguous_format)
        linear, norm, squash = self.head
        with th.autocast(device_type=x.device.type, dtype=th.bfloat16, enabled=bf16):
            maps = self.convs(x)
            if self.moments is None:
                x = linear(maps.flatten(1))
        if self.moments is not None:
            x = linear(self.moments(maps))  # in fp32: the moments are small numbers a bf16 rounding would blur
        # LayerNorm and tanh in fp32: the features feed every loss.
        return squash(norm(x.float()))
