"""The BEV backbone's first conv and shortcut on the occupied cells vs dense, side by side in one
process (a script, not a test).

  python benchmarks/bev_occupied.py                     # teacher, nuScenes geometry, the real frame
  python benchmarks/bev_occupied.py --model student_h --rounds 7

One set of random weights; the eval-mode forward (what `--mode complexity` times) compiled twice,
with `config.model.bev.occupied_first` True and False, then run alternately --rounds times (median
latency of each). Also: the BEV input's occupied cells, the largest difference of the head outputs
between the two, and the BEV backbone alone on the frame's own BEV input, timed the same way.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

from inference import FRAME  # the real nuScenes key frame (benchmarks/inference.py also puts the repo on sys.path)


def main() -> None:
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--model", default="teacher")
  ap.add_argument("--scale", default="nuscenes")
  ap.add_argument("--rounds", type=int, default=5)
  args = ap.parse_args()
  from mambakd_jax import hostmem
  hostmem.reexec_with_malloc_tunables()
  import jax
  import jax.numpy as jnp
  import numpy as np
  from mambakd_jax.bench import host
  from mambakd_jax.bench.complexity import frame_batch, load_points
  from mambakd_jax.models.detector import build_detector, init_detector
  from mambakd_jax.pipeline import load_config_file

  cfg = load_config_file(args.model, args.scale)
  pts = load_points(FRAME)
  batch = frame_batch(cfg, pts)
  jb = {k: jnp.asarray(v) for k, v in batch.items()}
  variables = init_detector(cfg, jax.random.PRNGKey(0), batch)
  print(f"machine: {host.describe()} | {args.model} at {args.scale} geometry, {FRAME.split('/')[-1]}, "
        f"{int(batch['voxel_mask'].sum())} voxels | median of {args.rounds} alternating rounds", flush=True)
  fwd, bev, outs = {}, {}, {}
  for occupied in (True, False):
    c = load_config_file(args.model, args.scale)
    c.model.bev.occupied_first = occupied
    det = build_detector(c)
    f = jax.jit(lambda v, b, det=det: (lambda o: (o.head, o.bev_in))(det.apply(v, b, train=False)))
    t0 = time.perf_counter()
    fwd[occupied] = f.lower(variables, jb).compile()
    compile_s = time.perf_counter() - t0
    head, bev_in = fwd[occupied](variables, jb)
    outs[occupied] = jax.tree.leaves(head)
    bb = jax.jit(lambda v, x, det=det: det.apply(v, x, False, method=lambda m, x, t: m.backbone2d(x, t)))
    bev[occupied] = (bb.lower(variables, bev_in).compile(), bev_in)
    print(f"occupied_first={occupied}: forward compiled in {compile_s:.1f} s", flush=True)
  occ = np.asarray(jnp.any(bev_in != 0, axis=-1))
  print(f"BEV input {tuple(bev_in.shape)}: {int(occ.sum())} occupied cells ({100 * occ.mean():.1f} %)")
  diff = max(float(jnp.max(jnp.abs(a - b))) for a, b in zip(outs[True], outs[False]))
  scale = max(float(jnp.max(jnp.abs(b))) for b in outs[False])
  print(f"head outputs: largest difference {diff:.2e} (largest value {scale:.2e})")
  times = {k: {True: [], False: []} for k in ("forward", "BEV backbone")}
  for _ in range(args.rounds):
    for occupied in (True, False):
      t0 = time.perf_counter()
      jax.block_until_ready(fwd[occupied](variables, jb))
      times["forward"][occupied].append(time.perf_counter() - t0)
      t0 = time.perf_counter()
      jax.block_until_ready(bev[occupied][0](variables, bev[occupied][1]))
      times["BEV backbone"][occupied].append(time.perf_counter() - t0)
  for what, t in times.items():
    on, off = statistics.median(t[True]), statistics.median(t[False])
    print(f"{what:>13}: occupied {on * 1e3:8.1f} ms   dense {off * 1e3:8.1f} ms   {off / on:5.2f}x   "
          f"(rounds occupied {[round(x * 1e3) for x in t[True]]}, dense {[round(x * 1e3) for x in t[False]]})")


if __name__ == "__main__":
  main()
