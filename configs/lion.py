"""LION baseline (LION-Mamba, happinesslz/LION `lion_backbone_one_stride.py`): the teacher's deep branch alone, as bare LION blocks
(no shallow branch, no MBB residual), same VFE / BEV backbone / TransFusion head.

  python -m mambakd_jax.main --config configs/lion.py:nuscenes --mode params
"""

from mambakd_jax.config import make_config


def get_config(arg=None):
  c = make_config(arg, name="lion")
  c.model.backbone3d.type = "lion"
  c.model.backbone3d.branches = ("deep",)
  return c
