"""Host memory: keep glibc's malloc from handing XLA:CPU's step buffers back to the kernel.

XLA:CPU allocates and frees its temporaries through malloc on every step, from several threads.
By default glibc serves them from per-thread arenas and mmap, and returns freed memory to the kernel;
the next step faults it in again, 4 KiB at a time. On a 2-core VM the demo KD step (teacher
forward excluded) made 328k minor page faults and spent 0.7-0.8 s of its 1.1-1.3 s wall in the kernel
(the main job: 140 M faults, 369 s of system time in 18.7 min). With one arena, no mmap and no trim
(the glibc tunables below, glibc manual "Memory Allocation Tunables") the heap is reused: 0 faults,
0.03 s in the kernel, 0.74-0.79 s wall (benchmarks/steps.py measures both ways). On glibc >= 2.35
with transparent huge pages available, `glibc.malloc.hugetlb=1` is added (fewer TLB misses).

A tunable is read when a process starts, so `reexec_with_malloc_tunables()` re-executes the running
command once with them set. It does nothing when GLIBC_TUNABLES already sets any malloc tunable, on
non-Linux or non-glibc systems, or with MAMBAKD_MALLOC_TUNABLES=0. The cost: the heap keeps its high-water
mark until the process exits.
"""

from __future__ import annotations

import os
import platform
import sys
from typing import Dict, Optional

TUNABLES = ("glibc.malloc.arena_max=1", "glibc.malloc.mmap_max=0",
            "glibc.malloc.trim_threshold=68719476736")   # 64 GiB: never trim
HUGETLB = "glibc.malloc.hugetlb=1"
OPT_OUT = "MAMBAKD_MALLOC_TUNABLES"
_THP_MODE = "/sys/kernel/mm/transparent_hugepage/enabled"


def _glibc_version() -> Optional[tuple]:
  name, ver = platform.libc_ver()
  if name != "glibc" or not ver:
    return None
  try:
    return tuple(int(p) for p in ver.split(".")[:2])
  except ValueError:
    return None


def _thp_available() -> bool:
  try:
    with open(_THP_MODE) as f:
      return "[never]" not in f.read()
  except OSError:
    return False


def malloc_env(environ: Optional[Dict[str, str]] = None) -> Optional[Dict[str, str]]:
  """A copy of `environ` (default os.environ) with the tunables added to GLIBC_TUNABLES, or None when
  any malloc tunable is already set, when opted out of, or when this host's libc is not glibc >= 2.26."""
  env = dict(os.environ if environ is None else environ)
  if env.get(OPT_OUT, "1") == "0" or sys.platform != "linux":
    return None
  cur = env.get("GLIBC_TUNABLES", "")
  if "glibc.malloc." in cur:
    return None
  ver = _glibc_version()
  if ver is None or ver < (2, 26):
    return None
  add = list(TUNABLES) + ([HUGETLB] if ver >= (2, 35) and _thp_available() else [])
  env["GLIBC_TUNABLES"] = ":".join(([cur] if cur else []) + add)
  return env


def reexec_with_malloc_tunables() -> None:
  """Re-executes this process's command line with `malloc_env()`; returns when there is nothing to
  do or the exec fails. Call it first thing in an entry point, before any thread starts."""
  env = malloc_env()
  argv = list(getattr(sys, "orig_argv", []) or [])
  if env is None or not argv:
    return
  try:
    sys.stdout.flush()
    sys.stderr.flush()
    os.execve(sys.executable, [sys.executable] + argv[1:], env)
  except OSError:
    return
