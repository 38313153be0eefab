"""CenterPoint baseline: sparse-convolution voxel encoder (submanifold res blocks, z-strided
sparse convs; `mambakd_jax/models/sparse_conv_encoder.py`) -> height compression -> the same BEV
backbone -> CenterHead (OpenPCDet `pcdet/models/dense_heads/center_head.py`).

  python -m mambakd_jax.main --config configs/centerpoint.py:nuscenes --mode params
"""

from mambakd_jax.config import make_config


def get_config(arg=None):
  c = make_config(arg, name="centerpoint")
  c.model.backbone3d.type = "sparse_conv"
  c.model.head.type = "center"
  return c
