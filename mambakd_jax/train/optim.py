"""OpenPCDet's `adam_onecycle` optimizer as an optax transformation.

The recipe (LION / DSVT nuScenes, OpenPCDet `optimization/`):
  * gradients clipped to a global norm of `grad_clip` (35);
  * Adam with betas (beta1 from the momentum schedule, 0.99), eps 1e-8, bias correction with the
    current beta1 (as torch.optim.Adam does when its betas are changed every step);
  * decoupled ("true") weight decay `p <- p * (1 - lr * wd)` applied together with the step, skipped for
    the Mamba `A_log` / `D` parameters, normalisation parameters and biases (as LION flags them);
  * one-cycle schedule over all `total_steps`: for the first `int(pct_start * total)` steps a cosine rise of
    the LR from LR/div to LR and a cosine fall of beta1 from moms[0] to moms[1]; afterwards a cosine fall of
    the LR from LR to LR/div/1e4 and a cosine rise of beta1 back to moms[0].

Step `s` of the schedule is the number of updates applied before the current one (the first update uses
s = 0, i.e. LR/div and beta1 = moms[0]), matching OpenPCDet which calls `lr_scheduler.step(it)` before
`optimizer.step()` with `it` counting from 0. The phase fraction is clipped to [0, 1] for s >= total.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.flatten_util import ravel_pytree

_NO_DECAY_LEAVES = ("bias", "scale", "D", "A_log")


def annealing_cos(start: Any, end: Any, pct: Any) -> Any:
  """Cosine interpolation from `start` (pct 0) to `end` (pct 1)."""
  return end + (start - end) / 2.0 * (jnp.cos(math.pi * pct) + 1.0)


def _phase(step: Any, total_steps: int, pct_start: float):
  """Returns (in_first_phase, pct within its phase) for an integer step (jnp scalar)."""
  if total_steps <= 0:
    raise ValueError(f"total_steps must be positive, got {total_steps}")
  if not 0.0 <= pct_start < 1.0:
    raise ValueError(f"pct_start must be in [0, 1), got {pct_start}")
  boundary = int(pct_start * total_steps)
  step = jnp.asarray(step, jnp.float32)
  first = step < boundary
  pct1 = jnp.clip(step / max(boundary, 1), 0.0, 1.0)
  pct2 = jnp.clip((step - boundary) / max(total_steps - boundary, 1), 0.0, 1.0)
  return first, pct1, pct2


def onecycle_lr(step: Any, total_steps: int, lr_max: float, div_factor: float = 10.0,
                pct_start: float = 0.4) -> jax.Array:
  """Learning rate at update `step` (0-based) of the one-cycle schedule. Scalar float32."""
  low = lr_max / div_factor
  first, pct1, pct2 = _phase(step, total_steps, pct_start)
  return jnp.where(first, annealing_cos(low, lr_max, pct1), annealing_cos(lr_max, low / 1e4, pct2))


def onecycle_momentum(step: Any, total_steps: int, moms: Sequence[float] = (0.95, 0.85),
                      pct_start: float = 0.4) -> jax.Array:
  """Adam beta1 at update `step`: cosine moms[0] -> moms[1] in phase 1, back to moms[0] in phase 2."""
  hi, lo = float(moms[0]), float(moms[1])
  first, pct1, pct2 = _phase(step, total_steps, pct_start)
  return jnp.where(first, annealing_cos(hi, lo, pct1), annealing_cos(lo, hi, pct2))


def _path_names(path) -> list:
  names = []
  for k in path:
    for attr in ("key", "name", "idx"):
      if hasattr(k, attr):
        names.append(str(getattr(k, attr)))
        break
  return names


def no_weight_decay(path) -> bool:
  """True for parameters excluded from weight decay (LION's `_no_weight_decay` + norms + biases).

  Excluded: leaves named `bias`, `scale` (flax norms), `D`, `A_log`, names starting with `A_log`/`D_`
  or matching `A_*_log` (per-direction Mamba parameters), and anything inside a module whose name
  contains "norm" (LayerNorm/BatchNorm/RMSNorm).
  """
  names = _path_names(path)
  if not names:
    return False
  leaf = names[-1]
  if leaf in _NO_DECAY_LEAVES or leaf.startswith("A_log") or leaf.startswith("D_"):
    return True
  if leaf.startswith("A_") and leaf.endswith("_log"):
    return True
  return any("norm" in n.lower() for n in names[:-1])


def weight_decay_mask(params: Any) -> Any:
  """Pytree of bools like `params`: True where weight decay applies."""
  return jax.tree_util.tree_map_with_path(lambda p, _: not no_weight_decay(p), params)


class AdamOneCycleState(NamedTuple):
  """count: () int32 updates applied; mu, nu: (P,) Adam moments of all parameters, flattened."""
  count: jax.Array
  mu: jax.Array
  nu: jax.Array


def _decay_vector(params: Any) -> np.ndarray:
  """(P,) float32 constant: 1 where weight decay applies, in `ravel_pytree` order."""
  leaves = jax.tree_util.tree_leaves_with_path(params)
  parts = [np.full((int(np.prod(np.shape(x))),), 0.0 if no_weight_decay(path) else 1.0, np.float32)
           for path, x in leaves]
  return np.concatenate(parts) if parts else np.zeros((0,), np.float32)


def adam_onecycle(total_steps: int, lr: float = 0.003, weight_decay: float = 0.05,
                  betas: Sequence[float] = (0.9, 0.99), moms: Sequence[float] = (0.95, 0.85),
                  pct_start: float = 0.4, div_factor: float = 10.0, grad_clip: float = 35.0,
                  eps: float = 1e-8) -> optax.GradientTransformation:
  """The full adam_onecycle update: clip -> Adam(beta1 schedule) -> decoupled wd (masked) -> -lr(step).

  All parameters are handled as one flattened vector (`ravel_pytree`), so the compiled update is a
  handful of vector ops instead of a dozen per parameter leaf (this keeps the jitted train step small).
  `betas[0]` is unused (the momentum schedule replaces beta1, as in fastai's OptimWrapper); betas[1] is
  beta2. `grad_clip <= 0` disables clipping. Bias correction uses the current beta1, as torch.optim.Adam
  does when its betas are changed every step.
  """
  if lr <= 0 or weight_decay < 0:
    raise ValueError(f"lr must be > 0 and weight_decay >= 0, got lr={lr}, weight_decay={weight_decay}")
  b2 = float(betas[1])
  clip = float(grad_clip) if grad_clip and grad_clip > 0 else None

  # The schedules as tables indexed by the update count (the phase is clipped from step total_steps
  # on): XLA would otherwise copy each scalar cos into every one of the ~1,000 per-leaf kernels of the
  # update, and each kernel that calls libm deepens the recursive link that loads a cached CPU
  # executable (mambakd_jax/compile_cache.py). One step at a time (lax.map): each entry equals, bit for
  # bit, the scalar schedule jitted at that step; evaluated now even when the optimizer is built
  # inside a trace.
  with jax.ensure_compile_time_eval():
    lr_table, b1_table = (np.asarray(t) for t in jax.lax.map(   # also validates total_steps / pct_start
        lambda s: (onecycle_lr(s, total_steps, lr, div_factor, pct_start),
                   onecycle_momentum(s, total_steps, moms, pct_start)),
        jnp.arange(total_steps + 1, dtype=jnp.int32)))

  def init_fn(params):
    flat, _ = ravel_pytree(params)
    return AdamOneCycleState(count=jnp.zeros([], jnp.int32), mu=jnp.zeros_like(flat), nu=jnp.zeros_like(flat))

  def update_fn(grads, state, params=None):
    if params is None:
      raise ValueError("adam_onecycle needs `params` in update() (decoupled weight decay)")
    g, unravel = ravel_pytree(grads)
    p, _ = ravel_pytree(params)
    g = g.astype(jnp.float32)
    if clip is not None:
      norm = jnp.sqrt(jnp.sum(jnp.square(g)))
      g = jnp.where(norm > clip, g * (clip / jnp.maximum(norm, 1e-30)), g)
    i = jnp.clip(state.count, 0, total_steps)
    b1, cur_lr = jnp.asarray(b1_table)[i], jnp.asarray(lr_table)[i]
    count = state.count + 1
    mu = b1 * state.mu + (1.0 - b1) * g
    nu = b2 * state.nu + (1.0 - b2) * jnp.square(g)
    c = count.astype(jnp.float32)
    step = (mu / (1.0 - jnp.power(b1, c))) / (jnp.sqrt(nu / (1.0 - jnp.power(b2, c))) + eps)
    if weight_decay > 0:
      step = step + weight_decay * jnp.asarray(_decay_vector(params)) * p
    return unravel((-cur_lr * step).astype(p.dtype)), AdamOneCycleState(count=count, mu=mu, nu=nu)

  return optax.GradientTransformation(init_fn, update_fn)


def make_optimizer(train_config, total_steps: int) -> optax.GradientTransformation:
  """adam_onecycle from a `config.train` section."""
  t = train_config
  return adam_onecycle(total_steps, lr=float(t.lr), weight_decay=float(t.weight_decay),
                       betas=tuple(t.betas), moms=tuple(t.moms), pct_start=float(t.pct_start),
                       div_factor=float(t.div_factor), grad_clip=float(t.grad_clip))
