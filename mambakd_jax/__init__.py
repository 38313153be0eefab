"""mambakd_jax: Mamba-based knowledge distillation for LiDAR 3D detection, in JAX/Flax."""

__version__ = "0.1.0"
