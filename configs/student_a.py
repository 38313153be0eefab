"""student-a: the paper's Table "Model Compression Results" row
(width 3DB 1, BB 0.5, DH 0.5; depth 3DB 1).

  python -m mambakd_jax.main --config configs/student_a.py            # demo scale, synthetic data
  python -m mambakd_jax.main --config configs/student_a.py:nuscenes   # the paper's nuScenes setting
"""

from mambakd_jax.config import make_config


def get_config(arg=None):
  return make_config(arg, name="student_a", width_3db=1, width_bb=0.5, width_dh=0.5, depth_3db=1)
