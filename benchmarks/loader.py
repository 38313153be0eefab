"""Loader throughput (samples/s) at demo size with 0 / 1 / 2 worker threads, vs the training step.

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


def _machine() -> str:
  try:
    import jax  # pylint: disable=g-import-not-at-top
    dev = jax.devices()[0]
    kind = f"{dev.platform}:{getattr(dev, 'device_kind', '')}"
  except Exception:  # pylint: disable=broad-except
    kind = "jax unavailable"
  return f"{platform.node()} | {platform.processor() or platform.machine()} | {os.cpu_count()} cpus | {kind}"


def time_loader(ds, batch_size: int, workers: int, batches: int) -> float:
  it = ds.iterator(batch_size, num_workers=workers, prefetch=2)
  next(it)  # warm-up (thread start, first file reads)
  t = time.perf_counter()
  for _ in range(batches):
    next(it)
  dt = time.perf_counter() - t
  it.close()
  return batches * batch_size / dt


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
  rows = []
  for w in (0, 1, 2):
    name = f"loader, {w} worker thread{'s' if w != 1 else ''}" if w else "loader, main thread"
    rows.append((name, time_loader(ds, bs, w, a.batches)))
  # get_batch (used by train/loop.StepSampler) with its per-sample thread pool
  t = time.perf_counter()
  for s in range(a.batches):
    ds.get_batch([(2 * s) % len(ds), (2 * s + 1) % len(ds)], 1)
  rows.append((f"get_batch, {int(cfg.data.num_workers)} sample threads",
               a.batches * bs / (time.perf_counter() - t)))
  try:
    import grain  # pylint: disable=g-import-not-at-top
    g = ds.as_grain(bs, 0).to_iter_dataset().mp_prefetch(grain.MultiprocessingOptions(num_workers=2))
    git = iter(g)
    next(git)  # spawns the 2 worker processes
    n = min(a.batches, ds.steps_per_epoch(bs) - 1)
    t = time.perf_counter()
    for _ in range(n):
      next(git)
    rows.append(("grain MapDataset + mp_prefetch, 2 processes", n * bs / (time.perf_counter() - t)))
    del git
  except Exception as e:  # pylint: disable=broad-except
    print(f"grain mp_prefetch: skipped ({type(e).__name__}: {str(e)[:200]})")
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
            f"loader (2 workers) / train step = {rows[2][1] / sps:.2f}", flush=True)
    except Exception as e:  # pylint: disable=broad-except
      print(f"train step: skipped ({type(e).__name__}: {str(e)[:200]})")


if __name__ == "__main__":
  main()
