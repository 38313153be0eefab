"""XLA compiler options of the training executables.

On CPU the train steps (student, teacher, KD, and the teacher forward inside KD) are compiled with
`xla_cpu_use_fusion_emitters=False`: XLA:CPU emits their fusions with its LLVM IR emitter instead of
the MLIR fusion emitters. Measured on the demo train steps (2-core AMD EPYC VM,
`python benchmarks/steps.py --variants mlir_emitters,current`, README "XLA:CPU's fusion emitters"):
35-45 % less peak host memory in the compile, half the object files, the steps 1.2-2.0x faster. The
nuScenes-geometry inference forward ran 1.2x slower with it, so inference keeps XLA's default.

The options go to `jax.jit(..., compiler_options=...)`, per executable: they are part of its
persistent-cache key, and nothing else in the process changes. MAMBAKD_XLA_CPU_FLAGS=0 turns them off.
"""

from __future__ import annotations

import os
from typing import Dict, Optional

TRAIN_CPU_OPTIONS: Dict[str, object] = {"xla_cpu_use_fusion_emitters": False}
OPT_OUT = "MAMBAKD_XLA_CPU_FLAGS"


def train_compiler_options(platform: Optional[str] = None) -> Optional[Dict[str, object]]:
  """Compiler options for a training executable on `platform` (default: jax's default backend),
  or None (XLA's defaults) off CPU or when opted out."""
  if os.environ.get(OPT_OUT, "1") == "0":
    return None
  if platform is None:
    import jax
    platform = jax.default_backend()
  return dict(TRAIN_CPU_OPTIONS) if platform == "cpu" else None
