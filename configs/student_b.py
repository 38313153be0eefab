"""student-b: the paper's Table "Model Compression Results" row
(width 3DB 0.75, BB 0.5, DH 0.5; depth 3DB 1).

  python -m mambakd_jax.main --config configs/student_b.py            # demo scale, synthetic data
  python -m mambakd_jax.main --config configs/student_b.py:nuscenes   # the paper's nuScenes setting
"""

from mambakd_jax.config import make_config


def get_config(arg=None):
  return make_config(arg, name="student_b", width_3db=0.75, width_bb=0.5, width_dh=0.5, depth_3db=1)
