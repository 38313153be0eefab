"""student-c: the paper's Table "Model Compression Results" row
(width 3DB 0.5, BB 0.25, DH 0.25; depth 3DB 1).

  python -m mambakd_jax.main --config configs/student_c.py            # demo scale, synthetic data
  python -m mambakd_jax.main --config configs/student_c.py:nuscenes   # the paper's nuScenes setting
"""

from mambakd_jax.config import make_config


def get_config(arg=None):
  return make_config(arg, name="student_c", width_3db=0.5, width_bb=0.25, width_dh=0.25, depth_3db=1)
