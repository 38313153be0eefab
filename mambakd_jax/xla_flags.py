"""XLA:CPU flags this package sets by default, through the XLA_FLAGS environment variable.

`--xla_cpu_use_fusion_emitters=false`: XLA:CPU emits its fusions with the LLVM IR emitter instead of
the MLIR fusion emitters. Measured on the demo train steps (2-core AMD EPYC VM,
`python benchmarks/steps.py --variants current,mlir_emitters`, README "XLA:CPU's fusion emitters"):
half the peak host memory of a compile, half the object files, and the teacher's step faster.

XLA reads XLA_FLAGS once, when jax creates its first backend, so `apply()` runs when `mambakd_jax`
is imported and has no effect in a process whose backends already exist. A flag that XLA_FLAGS
already names keeps the user's value; MAMBAKD_XLA_CPU_FLAGS=0 turns the defaults off. The variable is
part of jax's persistent-cache key, and subprocesses inherit it, so a child process and its parent
compile and load the same executables.
"""

from __future__ import annotations

import os
import sys
from typing import Dict, MutableMapping, Optional, Tuple

CPU_FLAGS: Tuple[str, ...] = ("--xla_cpu_use_fusion_emitters=false",)
OPT_OUT = "MAMBAKD_XLA_CPU_FLAGS"


def _name(flag: str) -> str:
  return flag.lstrip("-").split("=", 1)[0]


def with_cpu_flags(xla_flags: str, flags: Tuple[str, ...] = CPU_FLAGS) -> str:
  """`xla_flags` with each of `flags` appended unless a flag of the same name is already there."""
  present = {_name(f) for f in xla_flags.split()}
  add = [f for f in flags if _name(f) not in present]
  return " ".join([xla_flags.strip()] * bool(xla_flags.strip()) + add)


def backends_initialized() -> bool:
  """Whether jax has created its backends in this process (XLA_FLAGS is read then, and only then)."""
  xb = sys.modules.get("jax._src.xla_bridge")
  probe = getattr(xb, "backends_are_initialized", None)
  return bool(probe()) if probe is not None else False


def apply(environ: Optional[MutableMapping[str, str]] = None) -> Dict[str, str]:
  """Adds CPU_FLAGS to XLA_FLAGS in `environ` (default os.environ) unless opted out; returns
  {"XLA_FLAGS": value} as set (empty when nothing was changed)."""
  env = os.environ if environ is None else environ
  if env.get(OPT_OUT, "1") == "0":
    return {}
  cur = env.get("XLA_FLAGS", "")
  new = with_cpu_flags(cur)
  if new == cur:
    return {}
  env["XLA_FLAGS"] = new
  return {"XLA_FLAGS": new}
