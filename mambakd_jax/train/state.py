"""The training state: a plain pytree holding everything a resumed run needs."""

from __future__ import annotations

from typing import Any, Optional

import jax
import jax.numpy as jnp
import optax
from flax import struct
from jax.flatten_util import ravel_pytree


def global_norm(tree: Any) -> jax.Array:
  """L2 norm of all leaves together, via one flattened vector (a single reduction when jitted)."""
  flat, _ = ravel_pytree(tree)
  return jnp.sqrt(jnp.sum(jnp.square(flat.astype(jnp.float32))))


@struct.dataclass
class TrainState:
  """Params, BatchNorm statistics, optimizer state, step, RNG and the non-finite counters.

  step: () int32, number of train steps taken (skipped non-finite steps included).
  params: the trainable parameters (for distillation: {"detector": ..., "projector": ...}).
  batch_stats: BatchNorm running statistics (same nesting as the model's `batch_stats`).
  opt_state: the optax state of `tx`.
  rng: (2,) uint32 raw PRNG key, split once per step.
  nonfinite_in_row: () int32, consecutive steps whose loss or gradients were not finite.
  nonfinite_total: () int32, all such steps.
  tx: the optax transformation (static, not checkpointed).
  """

  step: jax.Array
  params: Any
  batch_stats: Any
  opt_state: Any
  rng: jax.Array
  nonfinite_in_row: jax.Array
  nonfinite_total: jax.Array
  tx: optax.GradientTransformation = struct.field(pytree_node=False)

  @classmethod
  def create(cls, params: Any, tx: optax.GradientTransformation, rng: jax.Array,
             batch_stats: Optional[Any] = None) -> "TrainState":
    return cls(step=jnp.zeros([], jnp.int32), params=params,
               batch_stats={} if batch_stats is None else batch_stats,
               opt_state=tx.init(params), rng=jnp.asarray(rng, jnp.uint32),
               nonfinite_in_row=jnp.zeros([], jnp.int32), nonfinite_total=jnp.zeros([], jnp.int32),
               tx=tx)

  def variables(self) -> dict:
    """The flax variables dict {"params", "batch_stats"} for `model.apply`."""
    v = {"params": self.params}
    if self.batch_stats:
      v["batch_stats"] = self.batch_stats
    return v

  def apply_gradients_if_finite(self, grads: Any, loss: jax.Array, new_batch_stats: Any,
                                new_rng: jax.Array) -> "TrainState":
    """One optimizer update, skipped (params/opt/batch-stats unchanged) if loss or grads are not finite.

    The step counter and RNG advance either way so that a resumed run consumes the same data and keys.
    """
    # A NaN / Inf anywhere makes the global norm non-finite: one reduction instead of one per leaf.
    finite = jnp.isfinite(loss) & jnp.isfinite(global_norm(grads))
    updates, opt_state = self.tx.update(grads, self.opt_state, self.params)
    # Skipped step: zero update (p + 0 == p) and the previous optimizer state.
    updates = jax.tree.map(lambda u: jnp.where(finite, u, jnp.zeros((), u.dtype)), updates)
    params = optax.apply_updates(self.params, updates)
    pick = lambda new, old: jax.tree.map(lambda a, b: jnp.where(finite, a, b), new, old)
    bad = (~finite).astype(jnp.int32)
    return self.replace(
        step=self.step + 1,
        params=params,
        opt_state=pick(opt_state, self.opt_state),
        batch_stats=pick(new_batch_stats, self.batch_stats) if self.batch_stats else self.batch_stats,
        rng=new_rng,
        nonfinite_in_row=jnp.where(finite, 0, self.nonfinite_in_row + 1),
        nonfinite_total=self.nonfinite_total + bad,
    )
