"""Data parallelism over a `jax.sharding.Mesh`: batch sharded along 'data', everything else replicated.

The same jitted step runs unchanged on 1..N devices (and on several hosts after
`maybe_initialize_distributed`): under `jax.jit` with these shardings XLA inserts the gradient all-reduce,
and BatchNorm statistics are computed over the global batch, so N devices compute the same update as one.
"""

from __future__ import annotations

import logging
import os
from typing import Any, Callable, Optional, Sequence

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

log = logging.getLogger(__name__)

_MULTIHOST_ENV = ("JAX_COORDINATOR_ADDRESS", "COORDINATOR_ADDRESS")


def maybe_initialize_distributed() -> bool:
  """Calls `jax.distributed.initialize()` when the environment describes a multi-host job.

  Triggers: JAX_COORDINATOR_ADDRESS (with JAX_NUM_PROCESSES / JAX_PROCESS_ID), or a SLURM / Open MPI
  launch with more than one task. Returns True when it initialised.
  """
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


def shard_batch(batch: dict, mesh: Mesh) -> dict:
  """Host numpy batch (this process's share of the global batch) -> global arrays sharded on 'data'."""
  sh = data_sharding(mesh)
  out = {}
  for k, v in batch.items():
    v = np.asarray(v)
    if v.ndim == 0:
      out[k] = jax.device_put(v, replicated(mesh))
    elif jax.process_count() > 1:
      out[k] = jax.make_array_from_process_local_data(sh, v)
    else:
      check_batch_divisible(v.shape[0], mesh)
      out[k] = jax.device_put(v, sh)
  return out


def replicate(tree: Any, mesh: Mesh) -> Any:
  """Puts every array leaf of `tree` fully replicated on the mesh."""
  return jax.device_put(tree, replicated(mesh))


def jit_data_parallel(fn: Callable, mesh: Mesh, num_replicated_args: int = 1,
                      donate_state: bool = False) -> Callable:
  """jit(fn) for `fn(*replicated_args, batch) -> (replicated_out...)`: the first `num_replicated_args`
  arguments (state, teacher variables, ...) and all outputs replicated, the last argument (the batch
  dict) sharded along 'data'."""
  rep, dat = replicated(mesh), data_sharding(mesh)
  in_sh = tuple([rep] * num_replicated_args) + (dat,)
  return jax.jit(fn, in_shardings=in_sh, out_shardings=rep,
                 donate_argnums=(0,) if donate_state else ())
