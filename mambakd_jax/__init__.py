"""mambakd_jax: Mamba-based knowledge distillation for LiDAR 3D detection, in JAX/Flax."""

from mambakd_jax import xla_flags as _xla_flags

_xla_flags.apply()   # before jax creates its backends: see mambakd_jax/xla_flags.py

__version__ = "0.1.0"
