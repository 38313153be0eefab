"""Sparse 3D backbones: LION layers and blocks, the paper's multi-branch block (MBB), the
multi-branch Mamba teacher backbone, and the CenterPoint-style sparse-conv encoder (re-exported).

Paper §III-B / Fig. 2; LION layers and blocks as in happinesslz/LION `pcdet/models/backbones_3d/lion_backbone_one_stride.py`:

* `LIONLayer` ("Mamba layer", Fig. 2b): for each direction in ("x", "y"): sort the voxels in
  LION's window order, cut them into fixed groups of `group_size`, run a bidirectional
  `MambaBlock` over (num_groups, G, C), scatter back. The 'y' pass reads the 'x' pass output.
* `LIONBlock` (deep branch, Fig. 2d): LION's U-shaped block of depth d. Encoder: d x [position
  embedding add -> LIONLayer -> save skip -> PatchMerging3D (2,2,2)]; decoder: d x [LIONLayer ->
  PatchExpanding3D (+ skip) -> LayerNorm]. Shift flags [False, shift] by index, as LION.
* `ShallowBranch` (Fig. 2c): submanifold Conv3D -> `layers` LIONLayers -> LayerNorm.
* `MultiBranchBlock` (Fig. 2a): both branches on the same voxels. fusion "sum" (the figure):
  out = x + shallow(x) + deep(x); fusion "concat" (the text): out = x + Linear([shallow, deep]).
* `MambaBackbone3D`: per block (MBB, or a bare LIONBlock for type "lion") then LION's `dow`
  (PatchMerging3D along z with voxel diffusion), then one LIONLayer (`linear_out`).

Static capacities: the first block runs on the input's N rows; the dow after block i writes S_i
rows (`MambaBackbone3D(..., stage_capacities=(S_0, ...))`, default N each; the detector passes
`data.buckets.stage_rows`, room for the voxels diffusion adds at every dow; merging alone never
creates more parents than children). Inside a LIONBlock of input capacity N, level l (after l
merges with stride (2,2,2)) has capacity ceil(N * coarse_capacity ** l), default
coarse_capacity = 0.5 (N, N/2, N/4 for depth 2). Real voxels that lose their parent slot are
counted: every module returns a `dropped` int32 count, and `MambaBackbone3D(...,
return_stats=True)` reports the total, so drops are never silent.
"""

from __future__ import annotations

import math
from typing import Dict, Optional, Sequence, Tuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from mambakd_jax.models.mamba import MambaBlock
from mambakd_jax.ops import window as win_ops
from mambakd_jax.ops.linear import dense_dot_general
from mambakd_jax.ops.merge import PatchExpanding3D, PatchMerging3D
from mambakd_jax.ops.sparse import neighbor_table, subm_conv3d
from mambakd_jax.ops.voxels import SparseVoxels

__all__ = [
    "LIONLayer", "PatchMerging3D", "PatchExpanding3D", "PositionEmbeddingLearned", "LIONBlock",
    "ShallowBranch", "MultiBranchBlock", "MambaBackbone3D", "SparseConvEncoder", "count_dropped",
    "level_capacities",
]

_PI = 3.1415  # LION writes pi as 3.1415 in its position embedding.


def count_dropped(mask: jax.Array, child_to_parent: jax.Array) -> jax.Array:
  """Number of valid rows (N,) whose parent slot was lost (child_to_parent[:N] < 0)."""
  c2p = child_to_parent[:mask.shape[0]]
  return jnp.sum((mask & (c2p < 0)).astype(jnp.int32))


def voxel_neighbors(voxels: SparseVoxels) -> jax.Array:
  """(N, 27) 3x3x3 submanifold neighbour table of `voxels` (see ops.sparse.neighbor_table)."""
  return neighbor_table(voxels.coords, voxels.mask, voxels.spatial_shape, voxels.batch_size, 3)


def level_capacities(n: int, depth: int, ratio: float) -> Tuple[int, ...]:
  """Capacities of the depth+1 levels of a LIONBlock: ceil(n * ratio**l), l = 0..depth."""
  if not 0.0 < ratio <= 1.0:
    raise ValueError(f"coarse_capacity ratio must be in (0, 1], got {ratio}")
  return tuple(max(1, math.ceil(n * ratio ** l)) for l in range(depth + 1))


def lion_layouts(voxels: SparseVoxels, window_shape: Sequence[int], group_size: int,
                 directions: Sequence[str] = ("x", "y"), shift: bool = False) -> Tuple:
  """One `window.GroupLayout` per direction: LION's window order of `voxels` cut into groups."""
  num_groups = win_ops.default_num_groups(voxels.capacity, int(group_size), voxels.batch_size)
  out = []
  for d in directions:
    perm = win_ops.window_sort_order(voxels.coords, voxels.mask, voxels.spatial_shape,
                                     tuple(window_shape), d, bool(shift), voxels.batch_size)
    out.append(win_ops.make_groups(voxels.coords, voxels.mask, perm, voxels.batch_size,
                                   int(group_size), num_groups))
  return tuple(out)


class _DirectionPass(nn.Module):
  """One direction of a LIONLayer: gather the window groups, MambaBlock, scatter back."""

  mamba: Dict
  deterministic: bool

  @nn.compact
  def __call__(self, feats: jax.Array, layout) -> Tuple[jax.Array, None]:
    grouped = win_ops.gather_groups(feats, layout)
    out = MambaBlock(**self.mamba, name="block")(grouped, layout.win_mask, self.deterministic)
    return win_ops.scatter_groups(out, layout, jnp.zeros_like(feats)), None


class LIONLayer(nn.Module):
  """One Mamba layer (Fig. 2b): a MambaBlock per direction over LION's window groups.

  Attributes:
    dim: C.
    window_shape: (Wx, Wy, Wz).
    group_size: G.
    directions: sequence of "x" / "y".
    shift: shift windows by W // 2.
    d_state, d_conv, expand, drop_path, scan_method: MambaBlock settings.
    stack_directions: run the direction passes as one `nn.scan` over stacked parameters (params
      "mamba/block/...", leading axis = direction): the same math, one compiled MambaBlock per
      layer instead of one per direction, but slower to run and to compile on CPU (the loop body
      is measured in config.py). False (default): one MambaBlock per direction ("mamba_x0", "mamba_y1", ...).
  __call__(voxels (N, C), train) -> voxels (N, C); padded rows stay zero.
  """

  dim: int
  window_shape: Sequence[int]
  group_size: int
  directions: Sequence[str] = ("x", "y")
  shift: bool = False
  d_state: int = 16
  d_conv: int = 4
  expand: int = 2
  drop_path: float = 0.2
  scan_method: str = "auto"
  stack_directions: bool = False

  @nn.compact
  def __call__(self, voxels: SparseVoxels, train: bool, layouts: Optional[Tuple] = None) -> SparseVoxels:
    """`layouts`: optional `lion_layouts(voxels, window_shape, group_size, directions, shift)` of
    these coordinates, shared by layers that see the same voxel set (the sort is computed once)."""
    if voxels.num_channels != self.dim:
      raise ValueError(f"LIONLayer(dim={self.dim}) got {voxels.num_channels} channels")
    feats = voxels.features
    if layouts is None:
      layouts = lion_layouts(voxels, self.window_shape, self.group_size, self.directions, self.shift)
    if len(layouts) != len(self.directions):
      raise ValueError(f"LIONLayer got {len(layouts)} layouts for directions {tuple(self.directions)}")
    mk = dict(d_model=self.dim, d_state=self.d_state, d_conv=self.d_conv, expand=self.expand,
              drop_path=self.drop_path, scan_method=self.scan_method, mask_is_prefix=True)
    if self.stack_directions and len(layouts) > 1:
      stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *layouts)
      passes = nn.scan(_DirectionPass, variable_axes={"params": 0},
                       split_rngs={"params": True, "dropout": True}, in_axes=0, length=len(layouts))
      feats, _ = passes(mk, not train, name="mamba")(feats, stacked)
      return voxels.with_features(feats)
    for i, (d, layout) in enumerate(zip(self.directions, layouts)):
      grouped = win_ops.gather_groups(feats, layout)
      out = MambaBlock(**mk, name=f"mamba_{d}{i}")(grouped, layout.win_mask, not train)
      feats = win_ops.scatter_groups(out, layout, jnp.zeros_like(feats))
    return voxels.with_features(feats)


class PositionEmbeddingLearned(nn.Module):
  """LION's absolute position embedding: Linear(3->C) -> BN -> ReLU -> Linear(C->C).

  Input per voxel: ((x - X/2)/X * 2pi, (y - Y/2)/Y * 2pi, (z - Z/2)/Z * 2pi) of the current
  whole sparse shape; (x, y) only when Z == 1. __call__(voxels, train) -> (N, C).
  """

  dim: int

  @nn.compact
  def __call__(self, voxels: SparseVoxels, train: bool) -> jax.Array:
    z_, y_, x_ = voxels.spatial_shape
    c = voxels.coords.astype(jnp.float32)
    pos = [(c[:, 3] - x_ / 2) / x_ * 2 * _PI, (c[:, 2] - y_ / 2) / y_ * 2 * _PI]
    if z_ > 1:
      pos.append((c[:, 1] - z_ / 2) / z_ * 2 * _PI)
    p = jnp.stack(pos, axis=-1)
    m = voxels.mask[:, None]
    h = nn.Dense(self.dim, dot_general=dense_dot_general, name="fc1")(p)
    h = nn.BatchNorm(use_running_average=not train, momentum=0.9, epsilon=1e-5, name="bn")(h, mask=m)
    h = jax.nn.relu(h)
    h = nn.Dense(self.dim, dot_general=dense_dot_general, name="fc2")(h)
    return jnp.where(m, h, 0)


def _mamba_kwargs(cfg) -> Dict:
  """LIONLayer settings from config.model.backbone3d."""
  return dict(d_state=int(cfg.d_state), d_conv=int(cfg.d_conv), expand=int(cfg.expand),
              drop_path=float(cfg.drop_path), scan_method=str(cfg.scan_method),
              stack_directions=bool(cfg.get("stack_directions", LIONLayer.stack_directions)))


class LIONBlock(nn.Module):
  """LION's block of depth d (the deep branch, Fig. 2d).

  Attributes:
    dim: C. depth: d (>= 1). window_shape (Wx, Wy, Wz) and group_size G (the same at every level,
    as LION). down_scale_xyz: internal merge stride. shift: shift flag of the odd layers.
    coarse_capacity: capacity ratio per level (see module docstring). mamba: MambaBlock kwargs.
  __call__(voxels, train) -> (voxels (N, C) at the input resolution, dropped () int32).
  """

  dim: int
  depth: int
  window_shape: Sequence[int]
  group_size: int
  down_scale_xyz: Sequence[int] = (2, 2, 2)
  shift: bool = True
  coarse_capacity: float = 0.5
  mamba: Optional[Dict] = None

  @nn.compact
  def __call__(self, voxels: SparseVoxels, train: bool, neighbors: Optional[jax.Array] = None,
               layouts0: Optional[Tuple] = None) -> Tuple[SparseVoxels, jax.Array]:
    """`neighbors` / `layouts0`: optional precomputed neighbour table and unshifted window layouts of
    the input voxels. Encoder layer i and decoder layer depth-i run on the same voxel set (level i),
    so their window layouts are computed once when their shift flags agree."""
    if self.depth < 1:
      raise ValueError(f"LIONBlock depth must be >= 1, got {self.depth}")
    mk = dict(self.mamba or {})
    caps = level_capacities(voxels.capacity, self.depth, self.coarse_capacity)
    x = voxels
    skips, maps = [], []
    layout_cache = {} if layouts0 is None else {(0, False): layouts0}

    def layouts(level: int, vox: SparseVoxels, sh: bool):
      if (level, sh) not in layout_cache:
        layout_cache[(level, sh)] = lion_layouts(vox, self.window_shape, self.group_size, shift=sh)
      return layout_cache[(level, sh)]

    dropped = jnp.zeros((), jnp.int32)
    for i in range(self.depth):
      sh = bool(self.shift) and i % 2 == 1
      x = x.with_features(x.features + PositionEmbeddingLearned(self.dim, name=f"pos_embed{i}")(x, train))
      x = LIONLayer(self.dim, tuple(self.window_shape), int(self.group_size), shift=sh,
                    name=f"enc{i}", **mk)(x, train, layouts(i, x, sh))
      skips.append(x)
      parent, c2p = PatchMerging3D(self.dim, tuple(self.down_scale_xyz), diffusion=False,
                                   out_capacity=caps[i + 1], name=f"merge{i}")(
                                       x, neighbors=neighbors if i == 0 else None)
      dropped = dropped + count_dropped(x.mask, c2p)
      maps.append(c2p)
      x = parent
    for i in range(self.depth):
      sh = bool(self.shift) and i % 2 == 1
      x = LIONLayer(self.dim, tuple(self.window_shape), int(self.group_size), shift=sh,
                    name=f"dec{i}", **mk)(x, train, layouts(self.depth - i, x, sh))
      skip, c2p = skips[-1 - i], maps[-1 - i]
      x = PatchExpanding3D(name=f"expand{i}")(x, skip, c2p)
      x = x.with_features(nn.LayerNorm(epsilon=1e-5, name=f"dec_norm{i}")(x.features))
    return x, dropped


class ShallowBranch(nn.Module):
  """Shallow Mamba branch (Fig. 2c): submanifold Conv3D (3^3, C->C) -> `layers` LIONLayers ->
  LayerNorm. __call__(voxels, train) -> voxels (N, C). layers = 0 leaves Conv3D -> LayerNorm."""

  dim: int
  layers: int
  window_shape: Sequence[int]
  group_size: int
  shift: bool = True
  mamba: Optional[Dict] = None

  @nn.compact
  def __call__(self, voxels: SparseVoxels, train: bool, neighbors: Optional[jax.Array] = None,
               layouts0: Optional[Tuple] = None) -> SparseVoxels:
    """`neighbors` / `layouts0`: optional precomputed neighbour table / unshifted window layouts."""
    if self.layers < 0:
      raise ValueError(f"ShallowBranch layers must be >= 0, got {self.layers}")
    c = voxels.num_channels
    kernel = self.param("conv_kernel", nn.initializers.variance_scaling(
        1.0, "fan_in", "truncated_normal", in_axis=(0, 1, 2, 3), out_axis=4), (3, 3, 3, c, self.dim))
    bias = self.param("conv_bias", nn.initializers.zeros, (self.dim,))
    f = subm_conv3d(voxels.features, voxels.coords, voxels.mask, kernel, voxels.spatial_shape,
                    voxels.batch_size, neighbors=neighbors, bias=bias)
    x = voxels.with_features(f)
    for i in range(self.layers):
      sh = bool(self.shift) and i % 2 == 1
      x = LIONLayer(self.dim, tuple(self.window_shape), int(self.group_size), shift=sh,
                    name=f"layer{i}", **dict(self.mamba or {}))(x, train, layouts0 if not sh else None)
    return x.with_features(nn.LayerNorm(epsilon=1e-5, name="norm")(x.features))


class MultiBranchBlock(nn.Module):
  """The paper's MBB (Fig. 2a): shallow and deep branches in parallel on the same voxels.

  Attributes:
    dim, depth (deep branch LION depth), shallow_layers, window_shape, group_size,
    down_scale_xyz, shift, coarse_capacity, mamba: as the branches.
    branches: subset of ("shallow", "deep").
    fusion: "sum" -> x + sum(branch outputs); "concat" -> x + Linear(concat(branch outputs)).
  __call__(voxels, train) -> (voxels (N, C), dropped () int32).
  """

  dim: int
  depth: int
  shallow_layers: int
  window_shape: Sequence[int]
  group_size: int
  branches: Sequence[str] = ("shallow", "deep")
  fusion: str = "sum"
  down_scale_xyz: Sequence[int] = (2, 2, 2)
  shift: bool = True
  coarse_capacity: float = 0.5
  mamba: Optional[Dict] = None

  @nn.compact
  def __call__(self, voxels: SparseVoxels, train: bool,
               neighbors: Optional[jax.Array] = None) -> Tuple[SparseVoxels, jax.Array]:
    """`neighbors`: optional `neighbor_table` of the input voxels (else computed here, once, for
    the shallow branch's Conv3D and the deep branch's first merging)."""
    br = tuple(self.branches)
    if not br or any(b not in ("shallow", "deep") for b in br) or len(set(br)) != len(br):
      raise ValueError(f"branches must be a non-empty subset of ('shallow', 'deep'), got {br}")
    if self.fusion not in ("sum", "concat"):
      raise ValueError(f"fusion must be 'sum' or 'concat', got {self.fusion!r}")
    outs = []
    dropped = jnp.zeros((), jnp.int32)
    if neighbors is None:
      neighbors = voxel_neighbors(voxels)
    # Both branches start with an unshifted LION layer on the same voxels: one window sort.
    layouts0 = lion_layouts(voxels, self.window_shape, self.group_size, shift=False)
    if "shallow" in br:
      outs.append(ShallowBranch(self.dim, int(self.shallow_layers), tuple(self.window_shape),
                                int(self.group_size), self.shift, self.mamba, name="shallow")(
                                    voxels, train, neighbors, layouts0).features)
    if "deep" in br:
      deep, d = LIONBlock(self.dim, int(self.depth), tuple(self.window_shape), int(self.group_size),
                          tuple(self.down_scale_xyz), self.shift, self.coarse_capacity, self.mamba,
                          name="deep")(voxels, train, neighbors, layouts0)
      outs.append(deep.features)
      dropped = dropped + d
    if self.fusion == "sum":
      fused = sum(outs[1:], outs[0])
    else:
      fused = nn.Dense(self.dim, dot_general=dense_dot_general, name="fuse")(jnp.concatenate(outs, axis=-1))
    return voxels.with_features(voxels.features + fused), dropped


def _block_list(cfg, key: str, n: int):
  v = list(cfg[key])
  if len(v) != n:
    raise ValueError(f"config.model.backbone3d.{key} has {len(v)} entries, expected num_blocks={n}")
  return v


class MambaBackbone3D(nn.Module):
  """The multi-branch Mamba 3D backbone (teacher / students) or the LION baseline.

  Attributes:
    cfg: config.model.backbone3d (type "multi_branch" or "lion").
  __call__(voxels (N, C_in), train, return_stats=False, stage_capacities=None) -> (final
  SparseVoxels on the grid (Z / prod(dow z strides), Y, X), tuple of block outputs (each block's
  output before its dow)), plus a stats dict {"dropped_voxels": () int32} when return_stats.
  `stage_capacities`: rows the dow after each block writes (None: N each), so the first block costs
  what its real voxels need and the later ones keep room for the voxels diffusion adds.
  """

  cfg: object

  @nn.compact
  def __call__(self, voxels: SparseVoxels, train: bool, return_stats: bool = False,
               stage_capacities: Optional[Sequence[int]] = None, stages: Optional[Tuple[int, int]] = None):
    """`stages` (start, stop): run only stages start..stop-1 of the num_blocks + 1 stages (stage i <
    num_blocks: block i and its dow; stage num_blocks: `linear_out`; `input_proj` belongs to stage 0),
    e.g. to read the real voxel count between stages (`deploy.staged`). Default: all of them."""
    b = self.cfg
    kind = str(b.type)
    if kind not in ("multi_branch", "lion"):
      raise ValueError(f"MambaBackbone3D needs backbone3d.type 'multi_branch' or 'lion', got {kind!r}")
    n_blocks = int(b.num_blocks)
    depths = _block_list(b, "depths", n_blocks)
    shallow = _block_list(b, "shallow_layers", n_blocks)
    windows = _block_list(b, "window_shapes", n_blocks)
    groups = _block_list(b, "group_sizes", n_blocks)
    dow_z = _block_list(b, "dow_strides_z", n_blocks)
    dim = int(b.feature_dim)
    mk = _mamba_kwargs(b)
    ratio = float(b.coarse_capacity)
    x = voxels
    start, stop = (0, n_blocks + 1) if stages is None else (int(stages[0]), int(stages[1]))
    if not 0 <= start < stop <= n_blocks + 1:
      raise ValueError(f"stages must be (start, stop) with 0 <= start < stop <= {n_blocks + 1}, got {stages}")
    caps = [x.capacity] * n_blocks if stage_capacities is None else [int(c) for c in stage_capacities]
    if len(caps) != n_blocks:
      raise ValueError(f"stage_capacities has {len(caps)} entries, expected num_blocks={n_blocks}")
    if start == 0 and x.num_channels != dim:
      x = x.with_features(nn.Dense(dim, dot_general=dense_dot_general, name="input_proj")(x.features))
    dropped = jnp.zeros((), jnp.int32)
    outs = []
    for i in range(start, min(stop, n_blocks)):
      # A block keeps its voxel set: its convolutions and the dow's descriptor share one table.
      nbr = voxel_neighbors(x)
      if kind == "lion":
        x, d = LIONBlock(dim, int(depths[i]), tuple(windows[i]), int(groups[i]), tuple(b.block_down_scales),
                         bool(b.shift), ratio, mk, name=f"block{i}")(x, train, nbr)
      else:
        x, d = MultiBranchBlock(dim, int(depths[i]), int(shallow[i]), tuple(windows[i]), int(groups[i]),
                                tuple(b.branches), str(b.fusion), tuple(b.block_down_scales), bool(b.shift),
                                ratio, mk, name=f"block{i}")(x, train, nbr)
      dropped = dropped + d
      outs.append(x)
      parent, c2p = PatchMerging3D(dim, (1, 1, int(dow_z[i])), diffusion=bool(b.diffusion),
                                   diff_scale=float(b.diff_scale), out_capacity=caps[i],
                                   name=f"dow{i}")(x, neighbors=nbr)
      dropped = dropped + count_dropped(x.mask, c2p)
      x = parent
    if stop > n_blocks:
      x = LIONLayer(dim, tuple(b.out_window), int(b.out_group_size), shift=bool(b.shift), name="linear_out",
                    **mk)(x, train)
    if return_stats:
      return x, tuple(outs), {"dropped_voxels": dropped}
    return x, tuple(outs)


from mambakd_jax.models.sparse_conv_encoder import SparseConvEncoder  # noqa: E402  (re-export)
