"""Detection heads: TransFusion-L (default) and CenterHead, plus `build_head(config)`."""

from __future__ import annotations

from typing import Any, Union

from mambakd_jax.models.heads.center import CenterHead
from mambakd_jax.models.heads.common import Detections
from mambakd_jax.models.heads.transfusion import TransFusionHead


def build_head(config: Any) -> Union[TransFusionHead, CenterHead]:
  """Head module from a full config (`config.model.head.type`: "transfusion" | "center")."""
  h = config.model.head
  d = config.data
  if h.type == "transfusion":
    return TransFusionHead.from_config(h, d.class_names, d.point_cloud_range, d.voxel_size)
  if h.type == "center":
    return CenterHead.from_config(h, d.class_names, d.point_cloud_range, d.voxel_size)
  raise ValueError(f"unknown config.model.head.type {h.type!r}; choose 'transfusion' or 'center'")


__all__ = ["CenterHead", "Detections", "TransFusionHead", "build_head"]
