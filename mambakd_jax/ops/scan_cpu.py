"""The Mamba block's two sequence kernels, the selective scan and its depthwise conv + SiLU, and a
stable int32 argsort, as native XLA:CPU kernels (XLA FFI), built on first use.

`csrc/scan_cpu.cc` holds five FFI handlers. The scan's forward op (dt = softplus(delta) * mask, the
recurrence, the D skip and the mask on the output; it also returns the state entering every
chunk of 64 steps) and its adjoint (the same math as `scan._fused_bwd` and the VJPs of the dt
preparation and the epilogue, each chunk's dt, states and decays recomputed from its saved state).
They keep one (d_inner, d_state) state per row in cache for the whole sequence and split rows
over threads, so a step costs a few vector instructions instead of a dozen XLA kernels, and no
dt array is written. `selective_scan(..., method="native")` uses them for float32, and so does
"auto" on CPU whenever the library builds (else "auto" is "fused"). The other two run the
block's depthwise conv over L with its SiLU (`conv1d_silu`), forward and backward, one pass over
the sequence each; `models.mamba.MambaBlock` uses them wherever its scan method is "native". The
fifth (`argsort_s32`) is a radix sort, O(n) where XLA:CPU's sort compares (a window sort of 18k
voxels: ~4 ms with `lax.sort` here); `ops.sparse.stable_argsort` uses it on CPU.

The library is compiled once per source / compiler / CPU with the system C++ compiler
(`$CXX`, else `c++`; jaxlib ships the FFI headers) into ~/.cache/mambakd_jax/native (or
$MAMBAKD_NATIVE_DIR), atomically, and registered with XLA as custom-call targets. Where that
fails (no compiler), `available()` is False with the reason in `unavailable_reason()`, and
method "native" raises one clear error.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import shutil
import subprocess
from typing import Optional, Tuple

import jax
import jax.numpy as jnp
import numpy as np

from mambakd_jax.bench import host

__all__ = ["available", "unavailable_reason", "core_fwd", "core_bwd", "conv1d_silu", "argsort_s32", "library_path"]

_SRC = os.path.join(os.path.dirname(os.path.abspath(__file__)), "csrc", "scan_cpu.cc")
_FLAGS = ("-O3", "-march=native", "-mprefer-vector-width=512", "-fno-math-errno", "-fno-trapping-math",
          "-std=c++17", "-shared",
          "-fPIC", "-pthread")
_TARGETS = {"mambakd_scan_fwd": "MambakdScanFwd", "mambakd_scan_bwd": "MambakdScanBwd",
            "mambakd_conv_fwd": "MambakdConvFwd", "mambakd_conv_bwd": "MambakdConvBwd",
            "mambakd_argsort_s32": "MambakdArgsortS32"}
DIR_ENV = "MAMBAKD_NATIVE_DIR"
DISABLE_ENV = "MAMBAKD_NO_NATIVE"   # "1": never build or use the native kernel


def _cpu_key() -> str:
  """The CPU model and feature-flag key (-march=native builds for this CPU)."""
  c = host.cpu_info()
  return f"{c['model']}|{c['isa_key']}"


def library_path(cxx: str) -> str:
  """Where the library for this source, compiler, flags and CPU lives."""
  with open(_SRC, "rb") as f:
    src = f.read()
  key = hashlib.sha256(src + " ".join((cxx,) + _FLAGS).encode() + _cpu_key().encode()
                       + jax.ffi.include_dir().encode()).hexdigest()[:16]
  root = os.environ.get(DIR_ENV) or os.path.join(os.path.expanduser("~"), ".cache", "mambakd_jax", "native")
  return os.path.join(root, f"scan_cpu-{key}.so")


@functools.lru_cache(maxsize=None)
def _load() -> Tuple[Optional[ctypes.CDLL], str]:
  """(library, "") after building and registering it, or (None, reason)."""
  if os.environ.get(DISABLE_ENV, "") == "1":
    return None, f"disabled by {DISABLE_ENV}=1"
  cxx = os.environ.get("CXX") or shutil.which("c++") or shutil.which("g++") or shutil.which("clang++")
  if not cxx:
    return None, "no C++ compiler found (set $CXX)"
  path = library_path(cxx)
  if not os.path.exists(path):
    from mambakd_jax.fileio import atomic_path
    try:
      with atomic_path(path) as tmp:
        cmd = [cxx, *_FLAGS, "-I", jax.ffi.include_dir(), _SRC, "-o", tmp]
        p = subprocess.run(cmd, capture_output=True, text=True)
        if p.returncode != 0:
          raise RuntimeError((p.stderr.strip().splitlines() or ["?"])[-1])
    except (OSError, RuntimeError) as e:
      return None, f"building {os.path.basename(_SRC)} failed: {e}"
  try:
    lib = ctypes.cdll.LoadLibrary(path)
    for name, sym in _TARGETS.items():
      jax.ffi.register_ffi_target(name, jax.ffi.pycapsule(getattr(lib, sym)), platform="cpu")
  except (OSError, AttributeError) as e:
    return None, f"loading {path} failed: {e}"
  return lib, ""


def available() -> bool:
  """True when the native kernel is built and registered (builds it on the first call)."""
  return _load()[0] is not None


def unavailable_reason() -> str:
  return _load()[1]


def _require():
  lib, why = _load()
  if lib is None:
    raise RuntimeError(f"selective_scan method 'native' is unavailable: {why}")


CHUNK = 64  # kChunk of csrc/scan_cpu.cc: steps between saved states


def core_fwd(u, delta, A, B, C, dskip, keep, live, reverse: bool, softplus: bool):
  """(y (R, L, D), starts (R, ceil(L / CHUNK), N, D)): the op's output and the state entering each
  chunk (the backward's residual). dt = softplus(delta) * keep (softplus False: delta * keep) and
  y = (recurrence readout + dskip * u) * keep, all in the kernel. u, delta (R, L, D), A (R, N, D)
  (state-major), B, C (R, L, N), dskip (D,), keep (R, L) 0 / 1, float32; live (R,) int32: rows where
  it is 0 are skipped and output zeros (valid only where such a row's keep is all 0)."""
  _require()
  r, length, d = u.shape
  n = B.shape[-1]
  outs = (jax.ShapeDtypeStruct(u.shape, jnp.float32),
          jax.ShapeDtypeStruct((r, -(-length // CHUNK), n, d), jnp.float32))
  return jax.ffi.ffi_call("mambakd_scan_fwd", outs, vmap_method="sequential")(
      u, delta, A, B, C, dskip, keep, jnp.asarray(live, jnp.int32),
      reverse=np.int64(bool(reverse)), softplus=np.int64(bool(softplus)))


def core_bwd(u, delta, A, B, C, dskip, keep, live, g, starts, reverse: bool, softplus: bool):
  """(du, ddelta, dA (R, N, D), dB, dC, ddskip (R, D)) of sum(g * y) for y = core_fwd(...)[0]; dA and
  ddskip per row. Rows with live == 0 get zero gradients."""
  _require()
  r, _, d = u.shape
  outs = tuple(jax.ShapeDtypeStruct(x.shape, jnp.float32) for x in (u, delta, A, B, C)) + (
      jax.ShapeDtypeStruct((r, d), jnp.float32),)
  return jax.ffi.ffi_call("mambakd_scan_bwd", outs, vmap_method="sequential")(
      u, delta, A, B, C, dskip, keep, jnp.asarray(live, jnp.int32), g, starts,
      reverse=np.int64(bool(reverse)), softplus=np.int64(bool(softplus)))


@functools.partial(jax.custom_vjp, nondiff_argnums=(3,))
def conv1d_silu(x, kernel, bias, anti_causal: bool = False):
  """silu(depthwise conv over L (+ bias)) of the Mamba block, forward and backward each one native
  kernel: x (R, L, C), kernel (K, C), bias (C,), float32; the same math as
  `models.mamba.depthwise_conv1d` followed by `jax.nn.silu` (causal, or anti-causal for the
  backward direction)."""
  _require()
  return jax.ffi.ffi_call("mambakd_conv_fwd", jax.ShapeDtypeStruct(x.shape, jnp.float32),
                          vmap_method="sequential")(x, kernel, bias, anti_causal=np.int64(bool(anti_causal)))


def _conv1d_silu_fwd(x, kernel, bias, anti_causal):
  return conv1d_silu(x, kernel, bias, anti_causal), (x, kernel, bias)


def _conv1d_silu_bwd(anti_causal, res, g):
  x, kernel, bias = res
  r, _, c = x.shape
  outs = (jax.ShapeDtypeStruct(x.shape, jnp.float32), jax.ShapeDtypeStruct((r,) + kernel.shape, jnp.float32),
          jax.ShapeDtypeStruct((r, c), jnp.float32))
  dx, dk, db = jax.ffi.ffi_call("mambakd_conv_bwd", outs, vmap_method="sequential")(
      x, kernel, bias, g, anti_causal=np.int64(bool(anti_causal)))
  return dx, jnp.sum(dk, axis=0), jnp.sum(db, axis=0)


conv1d_silu.defvjp(_conv1d_silu_fwd, _conv1d_silu_bwd)


def argsort_s32(keys):
  """Stable argsort (int32) of int32 `keys` along the last axis, ties in index order: the same
  permutation as `jnp.argsort(keys, axis=-1, stable=True)`, one native radix sort per row."""
  _require()
  keys = jnp.asarray(keys, jnp.int32)
  return jax.ffi.ffi_call("mambakd_argsort_s32", jax.ShapeDtypeStruct(keys.shape, jnp.int32),
                          vmap_method="broadcast_all")(keys)
