"""Data parallelism over a `jax.sharding.Mesh`: batch sharded along 'data', everything else replicated.

The same jitted step runs unchanged on 1..N devices and on several processes (after
`maybe_initialize_distributed`): under `jax.jit` with these shardings XLA inserts the gradient all-reduce,
and BatchNorm statistics are computed over the global batch, so N devices compute the same update as one.

Several processes: each one loads only its rows of every global batch (`process_rows`) and
`shard_batch` assembles the global array from the processes' shares
(`jax.make_array_from_process_local_data`); replicated trees are built from each process's identical
host copy (`replicate`).
"""

from __future__ import annotations

import logging
import os
from typing import Any, Callable, Optional, Sequence, Tuple

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

log = logging.getLogger(__name__)

_MULTIHOST_ENV = ("JAX_COORDINATOR_ADDRESS", "COORDINATOR_ADDRESS")


def maybe_initialize_distributed() -> bool:
  """Calls `jax.distributed.initialize()` when the environment describes a multi-host job.

  Triggers: JAX_COORDINATOR_ADDRESS (with JAX_NUM_PROCESSES / JAX_PROCESS_ID), or a SLURM / Open MPI
  launch with more than one task. Returns True when distributed is initialised (now or by an earlier
  call), so calling it twice is harmless.
  """
  if jax.distributed.is_initialized():
    return True
  env = os.environ
  if any(env.get(k) for k in _MULTIHOST_ENV):
    kw = {}
    addr = env.get("JAX_COORDINATOR_ADDRESS") or env.get("COORDINATOR_ADDRESS")
    kw["coordinator_address"] = addr
    if env.get("JAX_NUM_PROCESSES"):
      kw["num_processes"] = int(env["JAX_NUM_PROCESSES"])
    if env.get("JAX_PROCESS_ID"):
      kw["process_id"] = int(env["JAX_PROCESS_ID"])
    jax.distributed.initialize(**kw)
    return True
  if int(env.get("SLURM_NTASKS", "1")) > 1 or int(env.get("OMPI_COMM_WORLD_SIZE", "1")) > 1:
    jax.distributed.initialize()   # cluster auto-detection
    return True
  return False


def make_mesh(axis_names: Sequence[str] = ("data",), devices: Optional[Sequence[Any]] = None) -> Mesh:
  """1-D mesh over all (global) devices, named `axis_names[0]`."""
  if len(axis_names) != 1:
    raise ValueError(f"only a 1-D data-parallel mesh is supported, got axes {tuple(axis_names)}")
  devs = np.asarray(jax.devices() if devices is None else list(devices))
  return Mesh(devs.reshape(-1), tuple(axis_names))


def data_sharding(mesh: Mesh) -> NamedSharding:
  """Leading (batch) axis split over the mesh's data axis."""
  return NamedSharding(mesh, P(mesh.axis_names[0]))


def replicated(mesh: Mesh) -> NamedSharding:
  return NamedSharding(mesh, P())


def check_batch_divisible(batch_size: int, mesh: Mesh) -> None:
  n = mesh.devices.size
  if batch_size % n:
    raise ValueError(f"global batch size {batch_size} is not divisible by the {n} devices of the mesh; "
                     f"set --config.train.batch_size to a multiple of {n}")


def process_rows(mesh: Mesh, batch_size: int) -> Tuple[int, int]:
  """[start, stop) of the rows of a global batch of `batch_size` that live on this process's devices
  (the share it loads); (0, batch_size) in a single process."""
  check_batch_divisible(batch_size, mesh)
  if jax.process_count() == 1:
    return 0, int(batch_size)
  idx = data_sharding(mesh).addressable_devices_indices_map((int(batch_size),))
  rows = sorted({(sl[0].start or 0, batch_size if sl[0].stop is None else sl[0].stop) for sl in idx.values()})
  start, stop = rows[0][0], rows[-1][1]
  if sum(hi - lo for lo, hi in rows) != stop - start:
    raise ValueError(f"the rows of process {jax.process_index()} are not contiguous: {rows}")
  return int(start), int(stop)


def shard_batch(batch: dict, mesh: Mesh) -> dict:
  """Host numpy batch (this process's share of the global batch, `process_rows`) -> global arrays
  sharded on 'data'. 0-d values are replicated (every process must pass the same)."""
  sh = data_sharding(mesh)
  multi = jax.process_count() > 1
  out = {}
  for k, v in batch.items():
    v = np.asarray(v)
    if v.ndim == 0:
      out[k] = (jax.make_array_from_process_local_data(replicated(mesh), v, v.shape) if multi
                else jax.device_put(v, replicated(mesh)))
    elif multi:
      global_shape = (v.shape[0] * jax.process_count(),) + v.shape[1:]
      check_batch_divisible(global_shape[0], mesh)
      out[k] = jax.make_array_from_process_local_data(sh, v, global_shape)
    else:
      check_batch_divisible(v.shape[0], mesh)
      out[k] = jax.device_put(v, sh)
  return out


def agree_max(value: int) -> int:
  """The largest `value` over all processes (a collective: every process must call it, in the same
  order); `value` itself in a single process."""
  if jax.process_count() == 1:
    return int(value)
  from jax.experimental import multihost_utils  # pylint: disable=g-import-not-at-top
  return int(np.max(multihost_utils.process_allgather(np.asarray(value, np.int32))))


def sum_over_processes(values: np.ndarray) -> np.ndarray:
  """Element-wise sum of `values` over all processes (a collective, like `agree_max`)."""
  values = np.asarray(values)
  if jax.process_count() == 1:
    return values
  from jax.experimental import multihost_utils  # pylint: disable=g-import-not-at-top
  return np.asarray(multihost_utils.process_allgather(values)).sum(axis=0).astype(values.dtype)


def _host_value(x: Any) -> np.ndarray:
  """The full value of an array leaf on this host (fully replicated global arrays included)."""
  if isinstance(x, jax.Array) and not x.is_fully_addressable:
    if not x.is_fully_replicated:
      raise ValueError(f"cannot replicate an array sharded over other processes ({x.sharding})")
    x = x.addressable_data(0)
  return np.asarray(x)


def replicate(tree: Any, mesh: Mesh) -> Any:
  """Puts every array leaf of `tree` fully replicated on the mesh. With several processes each one
  passes its own copy (the same values everywhere: same seeds, or restored from one checkpoint)."""
  rep = replicated(mesh)
  if jax.process_count() == 1:
    return jax.device_put(tree, rep)

  def put(x):
    if isinstance(x, jax.Array) and x.sharding.is_equivalent_to(rep, x.ndim):
      return x
    if isinstance(x, jax.Array) and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
      data = _host_value(jax.random.key_data(x))
      return jax.random.wrap_key_data(jax.make_array_from_process_local_data(rep, data, data.shape),
                                      impl=jax.random.key_impl(x))
    v = _host_value(x)
    return jax.make_array_from_process_local_data(rep, v, v.shape)
  return jax.tree.map(put, tree)


def jit_data_parallel(fn: Callable, mesh: Mesh, num_replicated_args: int = 1,
                      donate_state: bool = False, loaded: bool = False) -> Callable:
  """jit(fn) for `fn(*replicated_args, batch) -> (replicated_out...)`: the first `num_replicated_args`
  arguments (state, teacher variables, ...) and all outputs replicated, the last argument (the batch
  dict) sharded along 'data'. Compiled with `xla_flags.train_compiler_options(loaded=loaded)`
  (`loaded`: another process compiles it, this one loads it from the persistent cache)."""
  from mambakd_jax.xla_flags import train_compiler_options
  rep, dat = replicated(mesh), data_sharding(mesh)
  in_sh = tuple([rep] * num_replicated_args) + (dat,)
  return jax.jit(fn, in_shardings=in_sh, out_shardings=rep,
                 donate_argnums=(0,) if donate_state else (), compiler_options=train_compiler_options(loaded=loaded))
