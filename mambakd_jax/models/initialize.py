"""Parameter initialisation without compiling the forward pass.

`flax` creates parameters by running the model's forward pass, and a jitted `model.init` hands XLA
the whole forward (every scan, sort and gather of the backbone) although none of it reaches the
returned variables: at our sizes that compile costs as much as half a train step's. `fast_init(fn)`
traces `fn` to a jaxpr, keeps only the equations its outputs depend on (plus effectful ones), and
runs that pruned program equation by equation. What is left is mostly the initialisers, each a
small jitted function that jax compiles once per shape and caches, so a model with hundreds of
parameters of a few dozen shapes initialises in seconds (a single XLA program of all of them
would compile every threefry instance separately). Same values as `jax.jit(fn)` (same keys, same
ops; float rounding may differ in the last bit).
"""

from __future__ import annotations

from typing import Any, Callable

import jax
from jax.extend import core as jcore


def prune_jaxpr(closed: jcore.ClosedJaxpr) -> jcore.ClosedJaxpr:
  """Dead-code elimination at the top level of a closed jaxpr (effectful equations are kept)."""
  jaxpr = closed.jaxpr
  live = {v for v in jaxpr.outvars if isinstance(v, jcore.Var)}
  kept = []
  for eqn in reversed(jaxpr.eqns):
    used = any(isinstance(v, jcore.Var) and not isinstance(v, jcore.DropVar) and v in live
               for v in eqn.outvars)
    if used or eqn.effects:
      kept.append(eqn)
      live.update(v for v in eqn.invars if isinstance(v, jcore.Var))
  kept.reverse()
  return closed.replace(jaxpr=jaxpr.replace(eqns=kept))


def fast_init(fn: Callable[..., Any]) -> Callable[..., Any]:
  """`fast_init(fn)(*args)` == `jax.jit(fn)(*args)` for a pure `fn`, running only what its outputs
  need (e.g. `fn = lambda rng, batch: model.init(rng, batch, train=False)`)."""

  def run(*args):
    closed, out_shape = jax.make_jaxpr(fn, return_shape=True)(*args)
    pruned = prune_jaxpr(closed)
    flat_out = jcore.jaxpr_as_fun(pruned)(*jax.tree.leaves(args))
    return jax.tree.unflatten(jax.tree.structure(out_shape), flat_out)

  return run
