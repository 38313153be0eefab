"""XLA compiler options of the training executables.

On CPU a train step (student, teacher, KD, and the teacher forward inside KD) that runs in the process
that compiles it is compiled with `xla_cpu_use_fusion_emitters=False`: XLA:CPU emits its fusions with
its LLVM IR emitter instead of the MLIR fusion emitters. Measured on the demo train steps (2-core AMD
EPYC VM, `python benchmarks/steps.py --variants mlir_emitters,current`, README "XLA:CPU's fusion
emitters"): 35-45 % less peak host memory in the compile, half the object files, and in the compiling
process the steps 1.2-2.0x faster. A step loaded from the persistent cache by a process that did not
compile it ran as fast or faster with XLA's default emitters (teacher 1.80-1.94 vs 2.20-2.25 s, KD
1.14-1.17 vs 1.26-1.44 s), so the steps that `pipeline.compile_in_child` compiles for the run to load
(`loaded=True`) keep XLA's defaults, as does inference (1.2x slower with the option).

The options go to `jax.jit(..., compiler_options=...)`, per executable: they are part of its
persistent-cache key, and nothing else in the process changes. MAMBAKD_XLA_CPU_FLAGS: unset: as
above; "0": XLA's defaults everywhere; "1": the options for loaded steps too.
"""

from __future__ import annotations

import os
from typing import Dict, Optional

TRAIN_CPU_OPTIONS: Dict[str, object] = {"xla_cpu_use_fusion_emitters": False}
OPT_OUT = "MAMBAKD_XLA_CPU_FLAGS"


def train_compiler_options(platform: Optional[str] = None, loaded: bool = False) -> Optional[Dict[str, object]]:
  """Compiler options for a training executable on `platform` (default: jax's default backend), or
  None (XLA's defaults) off CPU, when opted out, or for a `loaded` one (compiled by another process
  and loaded from the persistent cache by the one that runs it) unless MAMBAKD_XLA_CPU_FLAGS=1."""
  mode = os.environ.get(OPT_OUT, "")
  if mode not in ("", "0", "1"):
    raise ValueError(f"{OPT_OUT}={mode!r}: expected 0, 1 or unset")
  if mode == "0" or (loaded and mode != "1"):
    return None
  if platform is None:
    import jax
    platform = jax.default_backend()
  return dict(TRAIN_CPU_OPTIONS) if platform == "cpu" else None
