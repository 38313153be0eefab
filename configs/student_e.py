"""student-e: the paper's Table "Model Compression Results" row
(width 3DB 0.75, BB 0.5, DH 0.5; depth 3DB 0.5).

  python -m mambakd_jax.main --config configs/student_e.py            # demo scale, synthetic data
  python -m mambakd_jax.main --config configs/student_e.py:nuscenes   # the paper's nuScenes setting
"""

from mambakd_jax.config import make_config


def get_config(arg=None):
  return make_config(arg, name="student_e", width_3db=0.75, width_bb=0.5, width_dh=0.5, depth_3db=0.5)
