"""teacher: the paper's Table "Model Compression Results" row
(width 3DB 1, BB 1, DH 1; depth 3DB 1).

  python -m mambakd_jax.main --config configs/teacher.py            # demo scale, synthetic data
  python -m mambakd_jax.main --config configs/teacher.py:nuscenes   # the paper's nuScenes setting
"""

from mambakd_jax.config import make_config


def get_config(arg=None):
  return make_config(arg, name="teacher", width_3db=1, width_bb=1, width_dh=1, depth_3db=1)
