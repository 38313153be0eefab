"""Loader throughput (samples/s) at demo size, vs the training step: training batches in the
training order (train/loop.StepSampler over Dataset.get_batch) on the main thread and on 2 sample
threads (config.data.num_workers), and the in-order evaluation pass (Dataset.eval_iterator).

    python benchmarks/loader.py [--workdir /tmp/mambakd_bench] [--batches 12] [--with-model]

The synthetic demo dataroot is generated into <workdir>/data on first use (cached afterwards).
With --with-model it also times the jitted forward + backward of the demo detector on the same
batch (the loader keeps up when its samples/s exceed the step's). That row is opt-in because
compiling the demo detector on a 2-core CPU takes several minutes.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
from mambakd_jax.bench import host  # noqa: E402


def _machine() -> str:
  try:
    import jax  # pylint: disable=g-import-not-at-top
    dev = jax.devices()[0]
    kind = f"{dev.platform}:{getattr(dev, 'device_kind', '')}"
  except Exception:  # pylint: disable=broad-except
    kind = "jax unavailable"
  return f"{platform.node()} | {host.describe()} | {kind}"


def time_sampler(config, workdir: str, workers: int, batches: int) -> float:
  """StepSampler batches 1..batches (batch 0 warms up) with `workers` sample threads."""
  from mambakd_jax.data.pipeline import make_dataset  # pylint: disable=g-import-not-at-top
  from mambakd_jax.train.loop import StepSampler  # pylint: disable=g-import-not-at-top
  c = config.copy_and_resolve_references()
  c.data.num_workers = workers
  sampler = StepSampler(make_dataset(c, "train", True, workdir=workdir, progress=False),
                        int(c.train.batch_size), seed=int(c.train.seed))
  sampler.batch(0)  # warm-up (thread start, first file reads)
  t = time.perf_counter()
  for s in range(1, batches + 1):
    sampler.batch(s)
  dt = time.perf_counter() - t
  sampler.close()
  return batches * sampler.batch_size / dt


def time_eval(ds, batch_size: int, workers: int, batches: int) -> float:
  """eval_iterator batches 1..batches (batch 0 warms up) with `workers` sample threads."""
  it = ds.eval_iterator(batch_size, num_workers=workers)
  next(it)
  n = 0
  t = time.perf_counter()
  for _ in range(batches):
    if next(it, None) is None:
      break
    n += 1
  dt = time.perf_counter() - t
  it.close()
  return n * batch_size / max(dt, 1e-9)


def time_train_step(config, ds, batch_size: int, steps: int):
  import jax  # pylint: disable=g-import-not-at-top
  import jax.numpy as jnp  # pylint: disable=g-import-not-at-top
  from mambakd_jax.data.batch import BATCH_KEYS  # pylint: disable=g-import-not-at-top
  from mambakd_jax.models import detector as det  # pylint: disable=g-import-not-at-top
  batch = ds.get_batch(list(range(batch_size)), 0)
  variables = det.init_detector(config, jax.random.PRNGKey(0), batch)
  model = det.build_detector(config)

  def loss_fn(params, bstats, b, rng):
    out, upd = model.apply({"params": params, "batch_stats": bstats}, b, train=True,
                           rngs={"dropout": rng}, mutable=["batch_stats"])
    loss, _ = det.detector_loss(config, out, b)
    return loss, upd

  step = jax.jit(jax.value_and_grad(loss_fn, has_aux=True))
  b = {k: jnp.asarray(batch[k]) for k in BATCH_KEYS}
  t = time.perf_counter()
  (loss, _), g = step(variables["params"], variables["batch_stats"], b, jax.random.PRNGKey(1))
  jax.block_until_ready(g)
  compile_s = time.perf_counter() - t
  t = time.perf_counter()
  for i in range(steps):
    (loss, _), g = step(variables["params"], variables["batch_stats"], b, jax.random.PRNGKey(i))
  jax.block_until_ready(g)
  return steps * batch_size / (time.perf_counter() - t), compile_s, float(loss)


def main() -> None:
  ap = argparse.ArgumentParser()
  ap.add_argument("--workdir", default="/tmp/mambakd_bench")
  ap.add_argument("--batches", type=int, default=12)
  ap.add_argument("--steps", type=int, default=3)
  ap.add_argument("--with-model", action="store_true")
  a = ap.parse_args()
  from mambakd_jax.config import make_config  # pylint: disable=g-import-not-at-top
  from mambakd_jax.data.pipeline import make_dataset  # pylint: disable=g-import-not-at-top
  cfg = make_config("demo")
  bs = int(cfg.train.batch_size)
  t = time.perf_counter()
  ds = make_dataset(cfg, "train", True, workdir=a.workdir)
  prep = time.perf_counter() - t
  print(f"machine: {_machine()}")
  print(f"demo train split: {len(ds)} samples, batch {bs}, P={ds.P} V={ds.V} M={ds.M}, "
        f"prep/cache load {prep:.1f} s")
  rows = [("StepSampler.batch, main thread", time_sampler(cfg, a.workdir, 0, a.batches)),
          ("StepSampler.batch, 2 sample threads", time_sampler(cfg, a.workdir, 2, a.batches))]
  val = make_dataset(cfg, "val", False, workdir=a.workdir, progress=False)
  for w in (0, 2):
    rows.append((f"eval_iterator, {'main thread' if w == 0 else f'{w} sample threads'}",
                 time_eval(val, bs, w, a.batches)))
  base = rows[0][1]

  def show(rs):
    print(f"{'what':60s} {'samples/s':>10s} {'vs main thread':>15s}")
    for name, v in rs:
      print(f"{name:60s} {v:10.2f} {v / base:14.2f}x", flush=True)

  show(rows)
  if a.with_model:
    try:
      sps, comp, loss = time_train_step(cfg, ds, bs, a.steps)
      print(f"train step fwd+bwd (compile {comp:.0f} s, loss {loss:.3f}): {sps:.2f} samples/s; "
            f"StepSampler (2 sample threads) / train step = {rows[1][1] / sps:.2f}", flush=True)
    except Exception as e:  # pylint: disable=broad-except
      print(f"train step: skipped ({type(e).__name__}: {str(e)[:200]})")


if __name__ == "__main__":
  main()
