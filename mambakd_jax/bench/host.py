"""Which machine a number came from: CPU model, cores, vector ISA and a key of the CPU's feature flags.

XLA:CPU and the native scan kernel compile for the host's instruction set, so the same run on two CPU
models can differ in the last bits, and training amplifies that into different metrics (docs/results.md,
"Why the same seed gave two Livox tables"). Two results are bitwise comparable only when their `isa_key`
(and code, config and seed) agree; `pipeline.run` writes `cpu_info()` into results.json ("host").
"""

from __future__ import annotations

import hashlib
import os
import platform
from typing import Any, Dict, Optional

# Vector extensions from widest to narrowest, as /proc/cpuinfo names them.
_VECTOR_ISAS = ("avx512f", "avx2", "avx", "sse4_2", "neon", "asimd")


def parse_cpuinfo(text: str) -> Dict[str, Any]:
  """{"model", "vector_isa", "isa_key"} from the text of /proc/cpuinfo (x86 `flags`, arm `Features`)."""
  model, flags = "", set()
  for line in text.splitlines():
    key, _, value = line.partition(":")
    key = key.strip().lower()
    if key in ("model name", "cpu model", "hardware") and not model:
      model = value.strip()
    elif key in ("flags", "features"):
      flags.update(value.split())
  vector = next((v for v in _VECTOR_ISAS if v in flags), "")
  isa_key = hashlib.sha256(" ".join(sorted(flags)).encode()).hexdigest()[:12] if flags else ""
  return {"model": model, "vector_isa": vector, "isa_key": isa_key}


def cpu_info(cpuinfo_path: str = "/proc/cpuinfo") -> Dict[str, Any]:
  """This host: {"model", "cores", "arch", "vector_isa", "isa_key"}; empty strings where unknown."""
  text: Optional[str] = None
  try:
    with open(cpuinfo_path) as f:
      text = f.read()
  except OSError:
    pass
  info = parse_cpuinfo(text) if text else {"model": "", "vector_isa": "", "isa_key": ""}
  info["model"] = info["model"] or platform.processor() or platform.machine()
  info.update(cores=os.cpu_count(), arch=platform.machine())
  return info


def describe() -> str:
  """One line: "AMD EPYC | x86_64 | 2 cores | avx2 | isa 1a2b3c4d5e6f"."""
  c = cpu_info()
  return (f"{c['model']} | {c['arch']} | {c['cores']} cores | {c['vector_isa'] or 'vector isa unknown'} | "
          f"isa {c['isa_key'] or 'unknown'}")
