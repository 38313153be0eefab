"""KD methods by name: `config.distill.method` -> a `train.step.KDMethod` (None for "none").

Each entry is a builder `build(config, teacher_config, teacher_fns, teacher_out_shape) -> KDMethod`,
where `teacher_out_shape` is the teacher's `DetectorOutput` on an example batch (arrays or
`jax.ShapeDtypeStruct`s, e.g. from `jax.eval_shape`). Adding a KD method = one module with its
builder + one entry here; `train.step.make_step` and `pipeline.distill_student` need no change.
"""

from __future__ import annotations

from typing import Any, Callable, Dict, Optional

from mambakd_jax.train.step import KDMethod

NO_KD = "none"


def _paper(config, teacher_config, teacher_fns, teacher_out_shape) -> KDMethod:
  from mambakd_jax.distill import step
  del teacher_config
  return step.build(config, teacher_fns, teacher_out_shape)


def _baseline(config, teacher_config, teacher_fns, teacher_out_shape) -> KDMethod:
  from mambakd_jax.distill import baselines
  return baselines.build(config, teacher_config, teacher_fns, teacher_out_shape)


KD_METHODS: Dict[str, Callable[..., KDMethod]] = {
    "ours": _paper,                    # the paper: box-aware Mamba-feature KD + head KD (distill/step.py)
    "fitnet": _baseline,               # the paper's KD-table baselines (distill/baselines.py)
    "mimic": _baseline,
    "fg": _baseline,
    "sparsekd": _baseline,
    "pointdistiller": _baseline,
    "itkd": _baseline,
}


def names() -> list:
  return [NO_KD] + sorted(KD_METHODS)


def build_kd_method(config, teacher_config, teacher_fns, teacher_out_shape: Any) -> Optional[KDMethod]:
  """The KD method of `config.distill.method`; None for "none" (the student trains alone)."""
  method = str(config.distill.method)
  if method == NO_KD:
    return None
  if method not in KD_METHODS:
    raise ValueError(f"config.distill.method={method!r}: choose one of {names()}")
  return KD_METHODS[method](config, teacher_config, teacher_fns, teacher_out_shape)
