"""Feature projectors phi: student voxel features (N, C_S) -> teacher width (N, C_T).

All four take and return `SparseVoxels` (padded rows stay zero) and are called as
`projector.apply({"params": p}, voxels, train)`; their parameters belong to the student train state.

  * `MambaProjector` (the paper's default): Dense(C_S -> H) -> one bidirectional MambaBlock over the voxel
    sequence in window order (LION's 'x' window ordering, groups of `group_size`) -> Dense(H -> C_T).
  * `TransformerProjector`: same encoder structure with one post-norm Transformer encoder block
    (self-attention restricted to each group, padded slots masked) in place of the Mamba block.
  * `MLPProjector`: three Dense layers (ReLU between).
  * `Conv1x1Projector`: one Dense layer (a 1x1 convolution over voxels).
"""

from __future__ import annotations

from typing import Optional, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from mambakd_jax.ops import window as win
from mambakd_jax.ops.linear import dense_dot_general
from mambakd_jax.ops.voxels import SparseVoxels

PROJECTORS = ("mamba", "transformer", "mlp", "conv1x1")


def _grouped(voxels: SparseVoxels, x: jax.Array, window_shape: Sequence[int], group_size: int, fn) -> jax.Array:
  """Runs `fn(groups (G_n, L, C), mask (G_n, L)) -> (G_n, L, C')` over the window-ordered voxel sequence."""
  return win.lion_layer_apply(x, voxels.coords, voxels.mask, voxels.spatial_shape, voxels.batch_size,
                              window_shape, group_size, "x", False, fn)


class Conv1x1Projector(nn.Module):
  """phi = one Dense (1x1 conv)."""
  out_dim: int

  @nn.compact
  def __call__(self, voxels: SparseVoxels, train: bool = False) -> SparseVoxels:
    return voxels.with_features(nn.Dense(self.out_dim, dot_general=dense_dot_general, name="proj")(voxels.features))


class MLPProjector(nn.Module):
  """phi = Dense -> ReLU -> Dense -> ReLU -> Dense; hidden width defaults to out_dim."""
  out_dim: int
  hidden_dim: Optional[int] = None

  @nn.compact
  def __call__(self, voxels: SparseVoxels, train: bool = False) -> SparseVoxels:
    h = self.hidden_dim or self.out_dim
    x = nn.relu(nn.Dense(h, dot_general=dense_dot_general, name="fc0")(voxels.features))
    x = nn.relu(nn.Dense(h, dot_general=dense_dot_general, name="fc1")(x))
    return voxels.with_features(nn.Dense(self.out_dim, dot_general=dense_dot_general, name="fc2")(x))


class _EncoderBlock(nn.Module):
  """Post-norm Transformer encoder block over (G_n, L, C) with a (G_n, L) key mask."""
  num_heads: int
  ffn_dim: int

  @nn.compact
  def __call__(self, x: jax.Array, mask: jax.Array) -> jax.Array:
    c = x.shape[-1]
    attn_mask = nn.make_attention_mask(mask, mask)
    a = nn.MultiHeadDotProductAttention(num_heads=self.num_heads, qkv_features=c, out_features=c,
                                        name="attn")(x, x, mask=attn_mask)
    x = nn.LayerNorm(name="norm1")(x + a)
    f = nn.Dense(self.ffn_dim, dot_general=dense_dot_general, name="ffn0")(x)
    f = nn.Dense(c, dot_general=dense_dot_general, name="ffn1")(nn.relu(f))
    x = nn.LayerNorm(name="norm2")(x + f)
    return jnp.where(mask[..., None], x, 0)


class TransformerProjector(nn.Module):
  """phi = Dense in -> one Transformer encoder block over window-ordered voxel groups -> Dense out."""
  out_dim: int
  hidden_dim: Optional[int] = None
  window_shape: Sequence[int] = (8, 8, 2)
  group_size: int = 64
  num_heads: int = 2

  @nn.compact
  def __call__(self, voxels: SparseVoxels, train: bool = False) -> SparseVoxels:
    h = self.hidden_dim or self.out_dim
    heads = self.num_heads if h % self.num_heads == 0 else 1
    x = nn.Dense(h, dot_general=dense_dot_general, name="in_proj")(voxels.features)
    block = _EncoderBlock(num_heads=heads, ffn_dim=2 * h, name="block")
    x = _grouped(voxels, x, self.window_shape, self.group_size, block)
    return voxels.with_features(nn.Dense(self.out_dim, dot_general=dense_dot_general, name="out_proj")(x))


class MambaProjector(nn.Module):
  """phi = Dense in -> one MambaBlock over window-ordered voxel groups -> Dense out (paper default)."""
  out_dim: int
  hidden_dim: Optional[int] = None
  window_shape: Sequence[int] = (8, 8, 2)
  group_size: int = 64
  d_state: int = 16
  d_conv: int = 4
  expand: int = 2
  scan_method: str = "auto"

  @nn.compact
  def __call__(self, voxels: SparseVoxels, train: bool = False) -> SparseVoxels:
    from mambakd_jax.models.mamba import MambaBlock
    h = self.hidden_dim or self.out_dim
    x = nn.Dense(h, dot_general=dense_dot_general, name="in_proj")(voxels.features)
    block = MambaBlock(d_model=h, d_state=self.d_state, d_conv=self.d_conv, expand=self.expand,
                       drop_path=0.0, scan_method=self.scan_method, name="mamba")
    x = _grouped(voxels, x, self.window_shape, self.group_size,
                 lambda g, m: block(g, m, deterministic=not train))
    return voxels.with_features(nn.Dense(self.out_dim, dot_general=dense_dot_general, name="out_proj")(x))


def make_projector(kind: str, out_dim: int, model_config=None, feature_source: str = "final") -> nn.Module:
  """Builds phi by name (config.distill.projector).

  Windows / group size of the sequence projectors follow the distilled backbone level: the output stage
  (`out_window`, `out_group_size`) for "final", block i's (`window_shapes[i]`, `group_sizes[i]`) for
  "block<i>".
  """
  if kind not in PROJECTORS:
    raise ValueError(f"unknown projector {kind!r}; choose one of {PROJECTORS}")
  if out_dim < 1:
    raise ValueError(f"projector out_dim must be >= 1, got {out_dim}")
  kw = {}
  if model_config is not None and kind in ("mamba", "transformer"):
    b = model_config.backbone3d
    window, group = b.out_window, b.out_group_size
    if feature_source.startswith("block") and feature_source[5:].isdigit():
      i = int(feature_source[5:])
      if i < len(b.window_shapes):
        window, group = b.window_shapes[i], b.group_sizes[i]
    kw = dict(window_shape=tuple(int(v) for v in window), group_size=int(group))
    if kind == "mamba":
      kw.update(d_state=int(b.d_state), d_conv=int(b.d_conv), expand=int(b.expand),
                scan_method=str(b.scan_method))
  if kind == "mamba":
    return MambaProjector(out_dim=out_dim, **kw)
  if kind == "transformer":
    return TransformerProjector(out_dim=out_dim, **kw)
  if kind == "mlp":
    return MLPProjector(out_dim=out_dim)
  return Conv1x1Projector(out_dim=out_dim)
