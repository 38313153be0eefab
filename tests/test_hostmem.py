"""hostmem: the glibc malloc tunables, and that with them freed step buffers are reused, not faulted
in again (counted by the kernel: minor page faults of a process that allocates, touches and frees a
64 MiB buffer in a loop)."""

import os
import subprocess
import sys
import textwrap

import pytest

from mambakd_jax import hostmem

_GLIBC = hostmem._glibc_version()   # pylint: disable=protected-access

_PROBE = textwrap.dedent("""
    import os, resource, sys
    from mambakd_jax.hostmem import reexec_with_malloc_tunables
    reexec_with_malloc_tunables()
    import numpy as np
    def touch():
      a = np.empty(64 << 20, np.uint8)
      a[::4096] = 1
      del a
    touch()
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(5):
      touch()
    print(os.environ.get("GLIBC_TUNABLES", ""), resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
""")


def test_env_adds_tunables_once():
  if _GLIBC is None or _GLIBC < (2, 26) or sys.platform != "linux":
    assert hostmem.malloc_env({}) is None
    return
  env = hostmem.malloc_env({"GLIBC_TUNABLES": "glibc.rtld.optional_static_tls=512"})
  parts = env["GLIBC_TUNABLES"].split(":")
  assert parts[0] == "glibc.rtld.optional_static_tls=512"
  assert set(hostmem.TUNABLES) <= set(parts)
  # Already set (by us or by the user), or opted out: nothing to do, so no re-exec loop.
  assert hostmem.malloc_env(env) is None
  assert hostmem.malloc_env({"GLIBC_TUNABLES": "glibc.malloc.arena_max=4"}) is None
  assert hostmem.malloc_env({hostmem.OPT_OUT: "0"}) is None


def test_not_linux(monkeypatch):
  monkeypatch.setattr(sys, "platform", "darwin")
  assert hostmem.malloc_env({}) is None


def _probe(env_extra):
  env = {k: v for k, v in os.environ.items() if k != "GLIBC_TUNABLES"}
  env.update(env_extra)
  out = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True, check=True,
                       timeout=120).stdout.split()
  return (out[0] if len(out) > 1 else ""), int(out[-1])


@pytest.mark.skipif(_GLIBC is None or _GLIBC < (2, 26) or sys.platform != "linux", reason="glibc only")
def test_reexec_sets_tunables_and_buffers_are_reused():
  tun, faults = _probe({})
  assert set(hostmem.TUNABLES) <= set(tun.split(":"))
  off_tun, off_faults = _probe({hostmem.OPT_OUT: "0"})
  assert "glibc.malloc" not in off_tun
  # 5 passes over 16,384 pages: the default allocator maps the buffer afresh each time (or a few
  # huge pages each time, with numpy's THP hint), the tuned one reuses its heap.
  assert off_faults >= 5 * 16
  assert faults <= max(8, off_faults // 10), (faults, off_faults)
