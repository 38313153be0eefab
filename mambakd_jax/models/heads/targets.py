"""Target construction shared by the heads: Gaussian radius, heatmap drawing, box encode/decode.

All functions are jittable jnp with static shapes; padded GT rows are handled by `gt_mask`.

Box code (both heads expose `query_boxes` in this 10-d code; it is TransFusion's):
  (cx, cy, height, log dx, log dy, log dz, sin yaw, cos yaw, vx, vy)
  cx = (x - xmin) / (stride * voxel_x), cy likewise (continuous feature-grid units; the centre of
  cell i is i + 0.5), height = z_centre + 0.5 * dz (OpenPCDet TransFusion's "+0.5 dz" convention,
  undone exactly by `decode_boxes`).
"""

from __future__ import annotations

from typing import Sequence, Tuple

import jax
import jax.numpy as jnp


def gaussian_radius(height: jax.Array, width: jax.Array, min_overlap: float = 0.1) -> jax.Array:
  """OpenPCDet/CenterNet Gaussian radius (float, before int()) for boxes of size (height, width) cells.

  Minimum of the three quadratic roots, each divided by 2 (OpenPCDet's variant, not CenterPoint's 2a).
  """
  o = min_overlap
  h, w = height, width
  b1 = h + w
  c1 = w * h * (1 - o) / (1 + o)
  r1 = (b1 + jnp.sqrt(jnp.maximum(b1 ** 2 - 4 * c1, 0.0))) / 2
  b2 = 2 * (h + w)
  c2 = (1 - o) * w * h
  r2 = (b2 + jnp.sqrt(jnp.maximum(b2 ** 2 - 16 * c2, 0.0))) / 2
  a3 = 4 * o
  b3 = -2 * o * (h + w)
  c3 = (o - 1) * w * h
  r3 = (b3 + jnp.sqrt(jnp.maximum(b3 ** 2 - 4 * a3 * c3, 0.0))) / 2
  return jnp.minimum(jnp.minimum(r1, r2), r3)


def heatmap_radius(dx_cells: jax.Array, dy_cells: jax.Array, min_overlap: float, min_radius: int) -> jax.Array:
  """int32 radius max(min_radius, int(gaussian_radius(dy, dx))) for box sizes in feature cells."""
  r = gaussian_radius(dy_cells, dx_cells, min_overlap)
  return jnp.maximum(jnp.floor(jnp.maximum(r, 0.0)), float(min_radius)).astype(jnp.int32)


def draw_heatmap(center_int: jax.Array, radius: jax.Array, labels: jax.Array, mask: jax.Array,
                 grid_hw: Tuple[int, int], num_classes: int) -> jax.Array:
  """Draws one Gaussian per GT into a (H, W, K) heatmap, element-wise max per class.

  Args:
    center_int: (M, 2) int32 (x, y) cell of each GT. radius: (M,) int32.
    labels: (M,) int32 class. mask: (M,) bool (False rows draw nothing).
    grid_hw: static (H, W). num_classes: K.
  The Gaussian is exp(-(dx^2 + dy^2) / (2 sigma^2)), sigma = (2r + 1) / 6, on the
  (2r+1) x (2r+1) square around the centre, values < eps * max set to 0, peak exactly 1.
  """
  h, w = grid_hw
  ys = jnp.arange(h)[None, :, None]
  xs = jnp.arange(w)[None, None, :]
  cx = center_int[:, 0][:, None, None]
  cy = center_int[:, 1][:, None, None]
  r = radius[:, None, None]
  sigma = (2.0 * r.astype(jnp.float32) + 1.0) / 6.0
  ddx = (xs - cx).astype(jnp.float32)
  ddy = (ys - cy).astype(jnp.float32)
  g = jnp.exp(-(ddx ** 2 + ddy ** 2) / (2.0 * sigma ** 2))
  inside = (jnp.abs(xs - cx) <= r) & (jnp.abs(ys - cy) <= r)
  g = jnp.where(inside & (g >= jnp.finfo(jnp.float32).eps), g, 0.0)
  g = jnp.where(mask[:, None, None], g, 0.0)  # (M, H, W)
  seg = jnp.where(mask, labels, num_classes).astype(jnp.int32)
  hm = jax.ops.segment_max(g, seg, num_segments=num_classes + 1)[:num_classes]  # (K, H, W)
  hm = jnp.maximum(hm, 0.0)
  return jnp.transpose(hm, (1, 2, 0))


def grid_params(point_cloud_range: Sequence[float], voxel_size: Sequence[float], stride: float):
  """(xmin, ymin, cell_x, cell_y) of the head's feature grid."""
  return (float(point_cloud_range[0]), float(point_cloud_range[1]),
          float(voxel_size[0]) * stride, float(voxel_size[1]) * stride)


def check_grid(grid_hw: Tuple[int, int], point_cloud_range: Sequence[float], voxel_size: Sequence[float],
               stride: float, who: str) -> None:
  """Raises ValueError if the BEV map (H, W) does not tile point_cloud_range at voxel_size * stride."""
  h, w = grid_hw
  ew = int(round((point_cloud_range[3] - point_cloud_range[0]) / (voxel_size[0] * stride)))
  eh = int(round((point_cloud_range[4] - point_cloud_range[1]) / (voxel_size[1] * stride)))
  if (h, w) != (eh, ew):
    raise ValueError(f"{who}: BEV map is {h}x{w} (H x W) but point_cloud_range / (voxel_size * "
                     f"feature_map_stride={stride}) gives {eh}x{ew}; the head's geometry does not match its input")


def encode_boxes(boxes: jax.Array, point_cloud_range: Sequence[float], voxel_size: Sequence[float],
                 stride: float) -> jax.Array:
  """Metric boxes (..., 9) -> 10-d codes (..., 10) (see module docstring)."""
  xmin, ymin, sx, sy = grid_params(point_cloud_range, voxel_size, stride)
  cx = (boxes[..., 0] - xmin) / sx
  cy = (boxes[..., 1] - ymin) / sy
  hgt = boxes[..., 2] + 0.5 * boxes[..., 5]
  dims = jnp.log(jnp.maximum(boxes[..., 3:6], 1e-6))
  yaw = boxes[..., 6]
  vel = boxes[..., 7:9] if boxes.shape[-1] >= 9 else jnp.zeros(boxes.shape[:-1] + (2,), boxes.dtype)
  return jnp.concatenate([cx[..., None], cy[..., None], hgt[..., None], dims,
                          jnp.sin(yaw)[..., None], jnp.cos(yaw)[..., None], vel], axis=-1)


def decode_boxes(codes: jax.Array, point_cloud_range: Sequence[float], voxel_size: Sequence[float],
                 stride: float) -> jax.Array:
  """10-d codes (..., 10) -> metric boxes (..., 9) (x, y, z_centre, dx, dy, dz, yaw, vx, vy)."""
  if codes.shape[-1] != 10:
    raise ValueError(f"box codes must have 10 channels, got shape {codes.shape}")
  xmin, ymin, sx, sy = grid_params(point_cloud_range, voxel_size, stride)
  x = codes[..., 0] * sx + xmin
  y = codes[..., 1] * sy + ymin
  dims = jnp.exp(jnp.clip(codes[..., 3:6], -10.0, 10.0))
  z = codes[..., 2] - 0.5 * dims[..., 2]
  yaw = jnp.arctan2(codes[..., 6], codes[..., 7])
  return jnp.concatenate([x[..., None], y[..., None], z[..., None], dims, yaw[..., None], codes[..., 8:10]], -1)


def valid_gt(gt_boxes: jax.Array, gt_labels: jax.Array, gt_mask: jax.Array) -> jax.Array:
  """(..., M) bool: real GT rows with a class and positive BEV size."""
  return gt_mask & (gt_labels >= 0) & (gt_boxes[..., 3] > 0) & (gt_boxes[..., 4] > 0)


def gt_grid_centres(gt_boxes: jax.Array, point_cloud_range, voxel_size, stride) -> Tuple[jax.Array, jax.Array, jax.Array]:
  """Continuous (M, 2) centres, (M,) dx and (M,) dy in feature cells."""
  xmin, ymin, sx, sy = grid_params(point_cloud_range, voxel_size, stride)
  c = jnp.stack([(gt_boxes[:, 0] - xmin) / sx, (gt_boxes[:, 1] - ymin) / sy], -1)
  return c, gt_boxes[:, 3] / sx, gt_boxes[:, 4] / sy
