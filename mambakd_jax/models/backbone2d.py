"""BEV 2D backbone: OpenPCDet's BaseBEVResBackbone (as used by DSVT and LION), channel-last."""

from __future__ import annotations

from typing import Optional, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from mambakd_jax.ops.bev import OccupiedCells, conv3x3_occupied, dense_occupied, occupied_cells

# PyTorch BatchNorm2d(eps=1e-3, momentum=0.01) == flax momentum 0.99 (running-average decay).
_BN_EPS = 1e-3
_BN_MOMENTUM = 0.99


def _bn(train: bool, name: str) -> nn.BatchNorm:
  return nn.BatchNorm(use_running_average=not train, momentum=_BN_MOMENTUM, epsilon=_BN_EPS, name=name)


class PatchConv(nn.Module):
  """A bias-free k x k convolution whose windows do not overlap, as one matmul.

  `stride == size` (k x k, VALID; k = 1 included) is `nn.Conv(features, (k, k), (k, k),
  padding="VALID", use_bias=False)`; `stride > size == 1` is the strided 1x1 shortcut conv; with
  `transpose` it is `nn.ConvTranspose(features, (k, k), (k, k), padding="VALID", use_bias=False)`
  (stride == size). Same parameter ("kernel", (k, k, C_in, features), lecun-normal as flax's
  convs) and the same math up to float summation order: the patches are a reshape, so the
  product is a plain dot. XLA:CPU ran these convs at 29-110 GFLOP/s where its 3x3 convs and dots
  reach ~300 (`benchmarks/inference.py`, the nuScenes-geometry teacher).
  """

  features: int
  size: int = 1
  stride: int = 1
  transpose: bool = False

  @nn.compact
  def __call__(self, x: jax.Array, cells: Optional[OccupiedCells] = None) -> jax.Array:
    """x (B, H, W, C) -> (B, H', W', features). `cells` (1x1, stride 1 only): x is zero outside
    these cells, and the product is computed on them only (`ops.bev.dense_occupied`)."""
    k, s = int(self.size), int(self.stride)
    if not (s == k or (k == 1 and s >= 1)) or (self.transpose and s != k):
      raise ValueError(f"PatchConv needs stride == size (or a strided 1x1), got size {k}, stride {s}")
    b, h, w, c = x.shape
    kernel = self.param("kernel", nn.initializers.lecun_normal(), (k, k, c, self.features), jnp.float32)
    if self.transpose:
      # ConvTranspose (transpose_kernel=False) applies the spatially flipped kernel to each cell.
      kk = jnp.flip(kernel, (0, 1)).transpose(2, 0, 1, 3).reshape(c, k * k * self.features)
      y = jnp.dot(x.reshape(b * h * w, c), kk.astype(x.dtype))
      return y.reshape(b, h, w, k, k, self.features).transpose(0, 1, 3, 2, 4, 5).reshape(
          b, h * k, w * k, self.features)
    if cells is not None:
      if k != 1 or s != 1 or self.transpose:
        raise ValueError("PatchConv takes occupied cells for a 1x1, stride-1 conv only")
      return dense_occupied(x, kernel.reshape(c, self.features), cells)
    if k == 1:
      x = x[:, ::s, ::s]
      hh, ww = x.shape[1], x.shape[2]
      patches = x.reshape(b * hh * ww, c)
    else:
      hh, ww = h // k, w // k
      x = x[:, :hh * k, :ww * k]
      patches = x.reshape(b, hh, k, ww, k, c).transpose(0, 1, 3, 2, 4, 5).reshape(b * hh * ww, k * k * c)
    y = jnp.dot(patches, kernel.reshape(k * k * c, self.features).astype(x.dtype))
    return y.reshape(b, hh, ww, self.features)


class OccupiedConv3x3(nn.Module):
  """`nn.Conv(features, (3, 3), padding=1, use_bias=False)` (the same parameter: "kernel" (3, 3, C,
  features), lecun-normal) of a map that is zero outside `cells`, computed on those cells only
  (`ops.bev.conv3x3_occupied`)."""

  features: int

  @nn.compact
  def __call__(self, x: jax.Array, cells: OccupiedCells) -> jax.Array:
    kernel = self.param("kernel", nn.initializers.lecun_normal(), (3, 3, x.shape[-1], self.features),
                        jnp.float32)
    return conv3x3_occupied(x, kernel, cells)


class BasicBlock(nn.Module):
  """ResNet basic block: conv3x3(stride) BN ReLU conv3x3 BN (+ identity or 1x1-conv/BN shortcut) ReLU.

  `occupied`: the input is zero outside a few cells (the height-compressed voxels); at inference
  (train False, stride 1) conv1 and the 1x1 shortcut run on those cells only, with the same
  parameters and the same sums up to float order. Training keeps the dense convolutions.
  """

  features: int
  stride: int = 1
  downsample: bool = False
  occupied: bool = False

  @nn.compact
  def __call__(self, x: jax.Array, train: bool) -> jax.Array:
    """x (B, H, W, C) -> (B, H/stride, W/stride, features)."""
    s = (self.stride, self.stride)
    cells = occupied_cells(x) if self.occupied and not train and self.stride == 1 else None
    if cells is not None:
      y = OccupiedConv3x3(self.features, name="conv1")(x, cells)
    else:
      y = nn.Conv(self.features, (3, 3), s, padding=((1, 1), (1, 1)), use_bias=False, name="conv1")(x)
    y = nn.relu(_bn(train, "bn1")(y))
    y = nn.Conv(self.features, (3, 3), (1, 1), padding=((1, 1), (1, 1)), use_bias=False, name="conv2")(y)
    y = _bn(train, "bn2")(y)
    if self.downsample:
      idt = PatchConv(self.features, 1, self.stride, name="down_conv")(x, cells)
      idt = _bn(train, "down_bn")(idt)
    else:
      if x.shape[-1] != self.features or self.stride != 1:
        raise ValueError(f"BasicBlock without downsample needs C_in == features and stride 1; got "
                         f"C_in={x.shape[-1]}, features={self.features}, stride={self.stride}")
      idt = x
    return nn.relu(y + idt)


class BaseBEVResBackbone(nn.Module):
  """Multi-level residual BEV backbone with per-level up/down-sampling and concatenation.

  Level i: BasicBlock(F_i, stride S_i, downsample) then layer_nums[i] BasicBlock(F_i); levels run
  in sequence. Deblock i: stride u >= 1 -> ConvTranspose(kernel u, stride u); u < 1 -> Conv(kernel
  1/u, stride 1/u) (both as `PatchConv`); each without bias, then BN + ReLU. Output = concat of the
  deblocks.
  With the LION config (strides 1,2,2; upsample 0.5,1,2) (B, H, W, C) -> (B, H/2, W/2, sum(U)).
  The input is the height-compressed voxels, zero on empty cells, so at inference the first block's
  first conv and shortcut run on the occupied cells only (`BasicBlock.occupied`; `occupied_first`
  False keeps them dense: the same parameters and outputs up to float summation order).
  """

  layer_nums: Sequence[int]
  layer_strides: Sequence[int]
  num_filters: Sequence[int]
  upsample_strides: Sequence[float]
  num_upsample_filters: Sequence[int]
  occupied_first: bool = True

  @property
  def out_channels(self) -> int:
    return int(sum(self.num_upsample_filters))

  @property
  def out_stride(self) -> float:
    """Output cell size in input cells (2 for the LION config)."""
    return float(self.layer_strides[0]) / float(self.upsample_strides[0])

  def _check(self) -> None:
    n = len(self.layer_nums)
    lens = {"layer_strides": len(self.layer_strides), "num_filters": len(self.num_filters),
            "upsample_strides": len(self.upsample_strides),
            "num_upsample_filters": len(self.num_upsample_filters)}
    for k, v in lens.items():
      if v != n:
        raise ValueError(f"BaseBEVResBackbone: len({k})={v} must equal len(layer_nums)={n}")
    for u in self.upsample_strides:
      if u <= 0:
        raise ValueError(f"upsample_strides must be positive, got {list(self.upsample_strides)}")
      if u < 1 and abs(1.0 / u - round(1.0 / u)) > 1e-6:
        raise ValueError(f"upsample stride {u} < 1 must be 1/integer")
      if u >= 1 and abs(u - round(u)) > 1e-6:
        raise ValueError(f"upsample stride {u} >= 1 must be an integer")

  @nn.compact
  def __call__(self, x: jax.Array, train: bool) -> jax.Array:
    """x (B, H, W, C) -> (B, H', W', sum(num_upsample_filters))."""
    self._check()
    if x.ndim != 4:
      raise ValueError(f"BEV input must be (B, H, W, C), got shape {x.shape}")
    ups = []
    for i, (n, s, f) in enumerate(zip(self.layer_nums, self.layer_strides, self.num_filters)):
      x = BasicBlock(f, s, downsample=True, occupied=self.occupied_first and i == 0,
                     name=f"level{i}_block0")(x, train)
      for j in range(n):
        x = BasicBlock(f, 1, downsample=False, name=f"level{i}_block{j + 1}")(x, train)
      u = self.upsample_strides[i]
      uf = self.num_upsample_filters[i]
      if u >= 1:
        k = int(round(u))
        y = PatchConv(uf, k, k, transpose=True, name=f"deblock{i}_conv")(x)
      else:
        k = int(round(1.0 / u))
        y = PatchConv(uf, k, k, name=f"deblock{i}_conv")(x)
      y = nn.relu(_bn(train, f"deblock{i}_bn")(y))
      ups.append(y)
    shapes = {tuple(u.shape[1:3]) for u in ups}
    if len(shapes) != 1:
      raise ValueError(f"BaseBEVResBackbone deblock outputs have different sizes {sorted(shapes)}: the "
                       f"input H, W must be divisible by the product of layer_strides")
    return jnp.concatenate(ups, axis=-1)
