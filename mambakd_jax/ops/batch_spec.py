"""The padded, static-shape batch every model, loss and step consumes (shared by data/ and models/).

All arrays are numpy on the host and become jax arrays when fed to a jitted step.
Boxes are (x, y, z_centre, dx, dy, dz, yaw, vx, vy) in the LiDAR frame, yaw measured from +x
towards +y; labels are 0-based indices into `config.data.class_names`.
"""

from __future__ import annotations

from typing import Any, Dict

import numpy as np

BATCH_KEYS = (
    "points",        # (B, P, F) float32, F = 5 (x, y, z, intensity, time lag)
    "point_mask",    # (B, P) bool
    "point_voxel",   # (B, P) int32, index into the sample's voxel slots [0, V); -1 = dropped
    "voxel_coords",  # (B, V, 3) int32 as (z, y, x)
    "voxel_mask",    # (B, V) bool
    "gt_boxes",      # (B, M, 9) float32
    "gt_labels",     # (B, M) int32, -1 for padding
    "gt_mask",       # (B, M) bool
)

# Keys a batch may carry; absent means the default.
OPTIONAL_KEYS = (
    "labelled",      # (B,) bool: the frame's labels are known (default: every frame). An unlabelled
                     # frame has no GT boxes and adds nothing to the detection loss; KD still sees it
                     # (config.data.labelled_fraction, config.distill.box_source).
)


def check_batch(batch: Dict[str, Any]) -> None:
  """Raises ValueError naming the first missing key or inconsistent shape."""
  for k in BATCH_KEYS:
    if k not in batch:
      raise ValueError(f"batch is missing key {k!r}; expected keys {BATCH_KEYS}")
  b, p, _ = np.shape(batch["points"])
  v = np.shape(batch["voxel_coords"])[1]
  m = np.shape(batch["gt_boxes"])[1]
  expect = {
      "point_mask": (b, p), "point_voxel": (b, p), "voxel_coords": (b, v, 3),
      "voxel_mask": (b, v), "gt_boxes": (b, m, 9), "gt_labels": (b, m), "gt_mask": (b, m),
  }
  if "labelled" in batch:
    expect["labelled"] = (b,)
  for k, shape in expect.items():
    if tuple(np.shape(batch[k])) != shape:
      raise ValueError(f"batch[{k!r}] has shape {tuple(np.shape(batch[k]))}, expected {shape}")
