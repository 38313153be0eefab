"""One accelerator check in one command: tests, scan / sparse / step timings, inference memory, one JSON.

  python benchmarks/device_check.py --out docs/bench_gpu.json            # on a GPU, <= ~8 minutes
  python benchmarks/device_check.py --tiny --out /tmp/device_check.json  # CPU smoke test, tiny shapes

Every section runs in its own subprocess (`--section NAME`), so a crash, an out-of-memory or a
hang in one of them is recorded and the others still run, and each section's peak device memory
(`memory_stats()["peak_bytes_in_use"]`, where the backend has it) is its own. A section gets at
most its time cap and what is left of the global `--budget`; the JSON is rewritten after every
section, so a run killed from outside still leaves the finished ones. Sections, in order:

  env           backend, devices, jax version, device memory.
  pallas        the compiled Pallas scan kernel (interpret mode on CPU) against "sequential":
                values and gradients of every input, shared / per-row A, mask, both directions.
  scan          every scan method at LION's shapes (B=8, D=256, N=16, L 4096 and 1024), forward
                and forward+backward; Pallas at several block_d; XLA temp memory per compile.
  subm          subm_conv3d "gather" and "pairs" at ~20k voxels, C=64, fwd and fwd+bwd.
  infer_student_h / infer_teacher
                nuScenes-geometry inference (the real frame stacked to 10 sweeps), batch 1.
  tests         the accelerator-relevant tests (scan, scan_pallas, sparse, Mamba block, a
                detector / KD step) through pytest (run after "scan", before the rest).
  steps         demo-scale teacher / student train steps and the KD step (ms per step).

Times are best-of after a warm-up (compile) run, with jax.block_until_ready.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
import traceback

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

# (name, time cap in seconds on the full run; x3 with --tiny, where CPU compiles are slow)
SECTIONS = (("env", 30), ("pallas", 60), ("scan", 100), ("tests", 120), ("subm", 40),
            ("infer_student_h", 60), ("infer_teacher", 90), ("steps", 90))
TESTS = ("tests/test_scan.py", "tests/test_scan_pallas.py", "tests/test_sparse.py",
         "tests/test_mamba.py",
         "tests/test_detector.py::test_tiny_teacher_output_structure",
         "tests/test_distill_step.py::test_gradients_reach_student_and_projector_only")
FRAME = os.path.join(ROOT, "tests", "data", "mmdet3d_demo_nuscenes",
                     "n015-2018-07-24-11-22-45+0800__LIDAR_TOP__1532402927647951.pcd.bin")


# ------------------------------------------------------------------------------------------------
# Helpers used inside the section subprocesses.

def _time(fn, args, repeats=3, budget_s=10.0):
  """(compile + first run s, best run s, runs) of a jitted fn."""
  import jax
  t = time.perf_counter()
  jax.block_until_ready(fn(*args))
  first = time.perf_counter() - t
  best, runs, t_end = float("inf"), 0, time.perf_counter() + budget_s
  while runs < repeats and (runs == 0 or time.perf_counter() < t_end):
    t = time.perf_counter()
    jax.block_until_ready(fn(*args))
    best, runs = min(best, time.perf_counter() - t), runs + 1
  return first, best, runs


def _temp_mb(fn, args):
  try:
    ma = fn.lower(*args).compile().memory_analysis()
    return round(ma.temp_size_in_bytes / 2**20, 2)
  except Exception:  # memory analysis is optional per backend
    return None


def _peak_mb():
  import jax
  try:
    stats = jax.devices()[0].memory_stats() or {}
  except Exception:
    return None
  v = stats.get("peak_bytes_in_use")
  return None if v is None else round(v / 2**20, 1)


def _scan_inputs(rng, b, length, d, n, per_row_a=False):
  import jax.numpy as jnp
  import numpy as np
  f = lambda *s: jnp.asarray(rng.standard_normal(s), jnp.float32)
  a = -np.tile(np.arange(1, n + 1, dtype=np.float32), (d, 1))
  if per_row_a:
    a = np.tile(a[None], (b, 1, 1)) * rng.uniform(0.5, 1.5, (b, 1, 1)).astype(np.float32)
  return dict(u=f(b, length, d), delta=jnp.asarray(rng.uniform(-4.0, -1.0, (b, length, d)), jnp.float32),
              A=jnp.asarray(a), B=f(b, length, n), C=f(b, length, n), D=f(d), z=f(b, length, d),
              delta_bias=jnp.zeros((d,), jnp.float32))


# ------------------------------------------------------------------------------------------------
# Sections. Each returns a JSON-able dict.

def section_env(tiny):
  import jax
  devs = jax.devices()
  out = {"backend": jax.default_backend(), "jax": jax.__version__, "num_devices": len(devs),
         "devices": [str(d) for d in devs], "device_kind": devs[0].device_kind,
         "python": platform.python_version(), "host": platform.machine(), "cpus": os.cpu_count()}
  try:
    import jaxlib
    out["jaxlib"] = jaxlib.__version__
    stats = devs[0].memory_stats() or {}
    out["bytes_limit_gb"] = round(stats.get("bytes_limit", 0) / 2**30, 2) or None
  except Exception as e:
    out["memory_stats_error"] = repr(e)
  print(f"backend {out['backend']}, device {out['device_kind']} x{len(devs)}, jax {out['jax']}")
  return out


def section_pallas(tiny):
  """Compiled kernel vs sequential: max |difference| of y and of every gradient, relative to scale."""
  import jax
  import jax.numpy as jnp
  import numpy as np
  from mambakd_jax.ops.scan import selective_scan
  rng = np.random.default_rng(0)
  shape = (2, 37, 12, 3) if tiny else (4, 300, 96, 16)
  cases = []
  for per_row_a, reverse, masked in ((False, False, False), (True, True, True), (False, True, True)):
    b, length, d, n = shape
    x = _scan_inputs(rng, b, length, d, n, per_row_a)
    mask = jnp.asarray(rng.random((b, length)) < 0.7) if masked else None
    w = jnp.asarray(rng.standard_normal((b, length, d)), jnp.float32)
    names = tuple(x)

    def run(method):
      def loss(*args):
        y = selective_scan(**dict(zip(names, args)), delta_softplus=True, mask=mask, reverse=reverse,
                           method=method)
        return jnp.sum(y * w), y
      (_, y), g = jax.jit(jax.value_and_grad(loss, argnums=tuple(range(len(names))), has_aux=True))(
          *[x[k] for k in names])
      return np.asarray(y), [np.asarray(t) for t in g]

    y_p, g_p = run("pallas")
    y_s, g_s = run("sequential")
    err = {"y": float(np.abs(y_p - y_s).max() / max(1.0, np.abs(y_s).max()))}
    for k, a, r in zip(names, g_p, g_s):
      err["d" + k] = float(np.abs(a - r).max() / max(1.0, np.abs(r).max()))
    worst = max(err.values())
    cases.append({"per_row_a": per_row_a, "reverse": reverse, "mask": masked, "shape": shape,
                  "rel_err": err, "ok": bool(np.isfinite(worst) and worst < 1e-3)})
    print(f"pallas vs sequential {cases[-1]['shape']} per_row_a={per_row_a} reverse={reverse} "
          f"mask={masked}: worst rel err {worst:.2e}")
  return {"cases": cases, "ok": all(c["ok"] for c in cases)}


def section_scan(tiny):
  import jax
  import jax.numpy as jnp
  import numpy as np
  from mambakd_jax.ops.scan import default_method, selective_scan
  b, d, n = (2, 32, 4) if tiny else (8, 256, 16)
  lengths = (64,) if tiny else (4096, 1024)
  variants = [("sequential", {}), ("associative", {}), ("fused", {})]
  variants += [(f"pallas_bd{bd}", {"block_d": bd}) for bd in ((16, 32) if tiny else (32, 64, 128))]
  rows = []
  rng = np.random.default_rng(0)
  for length in lengths:
    x = _scan_inputs(rng, b, length, d, n)
    args = tuple(x.values())
    for mode in ("fwd", "fwd+bwd"):
      for name, kw in variants:
        if name.startswith("pallas"):
          from mambakd_jax.ops.scan_pallas import selective_scan_pallas
          f = lambda *a, kw=kw: selective_scan_pallas(*a, True, **kw)
        else:
          f = lambda *a, name=name: selective_scan(*a, delta_softplus=True, method=name)
        fn = f if mode == "fwd" else jax.grad(lambda *a, f=f: jnp.sum(f(*a) * a[0]),
                                              argnums=tuple(range(len(args))))
        row = {"L": length, "mode": mode, "method": name}
        try:
          jf = jax.jit(fn)
          first, best, runs = _time(jf, args, repeats=5, budget_s=5.0)
          row.update(ms=round(best * 1e3, 3), first_s=round(first, 2), runs=runs,
                     temp_mb=_temp_mb(jf, args))
        except Exception as e:
          row["error"] = f"{type(e).__name__}: {str(e)[:300]}"
        rows.append(row)
        print(json.dumps(row), flush=True)
  return {"shape": {"B": b, "D": d, "N": n}, "auto_resolves_to": default_method(), "rows": rows}


def section_subm(tiny):
  import jax
  import jax.numpy as jnp
  import numpy as np
  from mambakd_jax.ops.sparse import neighbor_table, subm_conv3d
  rng = np.random.default_rng(0)
  shape = (8, 40, 40) if tiny else (32, 360, 360)
  n_vox, c = (500, 16) if tiny else (20000, 64)
  # clustered voxels (surfaces of a few blobs), unique
  centres = rng.uniform(0, 1, (32, 3)) * np.array(shape)
  pts = centres[rng.integers(0, 32, n_vox * 3)] + rng.normal(0, 4.0, (n_vox * 3, 3))
  zyx = np.clip(np.round(pts), 0, np.array(shape) - 1).astype(np.int32)
  zyx = np.unique(zyx, axis=0)[:n_vox]
  coords = jnp.asarray(np.concatenate([np.zeros((len(zyx), 1), np.int32), zyx], 1))
  mask = jnp.ones((len(zyx),), bool)
  feats = jnp.asarray(rng.standard_normal((len(zyx), c)), jnp.float32)
  kernel = jnp.asarray(rng.standard_normal((3, 3, 3, c, c)) * 0.05, jnp.float32)
  nbr = jax.jit(lambda co, m: neighbor_table(co, m, shape, 1))(coords, mask)
  rows = []
  for impl in ("gather", "pairs"):
    conv = lambda f, k, impl=impl: subm_conv3d(f, coords, mask, k, shape, 1, neighbors=nbr, impl=impl)
    for mode in ("fwd", "fwd+bwd"):
      fn = conv if mode == "fwd" else jax.grad(lambda f, k, conv=conv: jnp.sum(jnp.square(conv(f, k))),
                                               argnums=(0, 1))
      row = {"impl": impl, "mode": mode, "voxels": int(len(zyx)), "C": c}
      try:
        jf = jax.jit(fn)
        first, best, runs = _time(jf, (feats, kernel), repeats=5, budget_s=5.0)
        row.update(ms=round(best * 1e3, 3), first_s=round(first, 2), temp_mb=_temp_mb(jf, (feats, kernel)))
      except Exception as e:
        row["error"] = f"{type(e).__name__}: {str(e)[:300]}"
      rows.append(row)
      print(json.dumps(row), flush=True)
  return {"grid": shape, "rows": rows}


def _infer(name, tiny):
  from mambakd_jax.bench import complexity as cx
  from mambakd_jax.pipeline import load_config_file
  cfg = load_config_file(name, "tiny" if tiny else "nuscenes")
  pts = None if tiny else cx.stack_sweeps(cx.load_points(FRAME), num_sweeps=10)
  t = time.perf_counter()
  r = cx.measure_complexity(cfg, pts, runs=2 if tiny else 5, warmup=1)
  r["wall_s"] = round(time.perf_counter() - t, 1)
  r["peak_device_mb"] = _peak_mb()
  print(json.dumps(r))
  return r


def section_infer_student_h(tiny):
  return _infer("student_h", tiny)


def section_infer_teacher(tiny):
  return _infer("teacher", tiny)


def section_steps(tiny):
  """Teacher / student train steps and the KD step at demo scale (tiny with --tiny)."""
  import tempfile
  import jax
  from mambakd_jax.distill import registry
  from mambakd_jax.models.initialize import fast_init
  from mambakd_jax.pipeline import datasets, example_batch, load_config_file, teacher_config
  from mambakd_jax.train import loop
  from mambakd_jax.train import step as train_step
  scale = "tiny" if tiny else "demo"
  s_cfg = load_config_file("student_h", scale)
  t_cfg = teacher_config(s_cfg)
  work = os.environ.get("DEVICE_CHECK_WORKDIR") or tempfile.mkdtemp(prefix="device_check_")
  train_ds, _ = datasets(s_cfg, os.path.join(work, scale))
  batch = {k: jax.numpy.asarray(v) for k, v in example_batch(train_ds).items()}
  out = {"scale": scale, "batch_size": int(s_cfg.train.batch_size)}
  rng = jax.random.PRNGKey(0)
  states = {}
  for tag, cfg in (("teacher", t_cfg), ("student_h", s_cfg)):
    fns = loop.detector_fns(cfg)
    state = loop.create_state(cfg.train, fns.init(rng, batch), 100, rng)
    step = jax.jit(train_step.make_step(fns))
    first, best, runs = _time(lambda s, b: step(s, b)[1]["loss"], (state, batch), repeats=3, budget_s=20.0)
    out[tag + "_train_step"] = {"ms": round(best * 1e3, 2), "first_s": round(first, 1), "runs": runs}
    states[tag] = (fns, state)
    print(tag, out[tag + "_train_step"], flush=True)
  (t_fns, t_state), (s_fns, s_state) = states["teacher"], states["student_h"]
  t_vars = {"params": t_state.params, "batch_stats": t_state.batch_stats}
  t_shape = jax.eval_shape(lambda v, b: t_fns.apply(v, b, False, None)[0], t_vars, batch)
  method = registry.build_kd_method(s_cfg, t_cfg, t_fns, t_shape)
  s_vars = {"params": s_state.params, "batch_stats": s_state.batch_stats}
  kd_params = fast_init(lambda sv, tv, b, r: train_step.init_kd_params(method, s_fns, sv, t_fns, tv, b, r))(
      s_vars, t_vars, batch, rng)
  kd_state = loop.create_state(s_cfg.train, s_vars, 100, rng, {method.param_key: kd_params})
  kd = jax.jit(train_step.make_step(s_fns, kd=method, teacher_fns=t_fns))
  first, best, runs = _time(lambda s, t, b: kd(s, t, b)[1]["loss"], (kd_state, t_vars, batch), repeats=3,
                            budget_s=20.0)
  out["kd_step"] = {"ms": round(best * 1e3, 2), "first_s": round(first, 1), "runs": runs,
                    "method": str(s_cfg.distill.method), "projector": str(s_cfg.distill.projector)}
  out["peak_device_mb"] = _peak_mb()
  print("kd", out["kd_step"], flush=True)
  return out


def section_tests(tiny, timeout_s=115):
  targets = ["tests/test_scan_pallas.py::test_default_tiling"] if tiny else list(TESTS)
  cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:xdist", "-p", "no:cacheprovider", *targets]
  t = time.perf_counter()
  try:
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout_s)
    tail, rc = (proc.stdout + proc.stderr)[-3000:], proc.returncode
  except subprocess.TimeoutExpired as e:
    out = e.stdout.decode() if isinstance(e.stdout, bytes) else (e.stdout or "")
    tail, rc = out[-3000:] + f"\n[timed out after {timeout_s}s]", None
  summary = [ln for ln in tail.splitlines() if " passed" in ln or " failed" in ln or "error" in ln]
  print(tail[-1500:])
  return {"targets": targets, "returncode": rc, "passed": rc == 0, "wall_s": round(time.perf_counter() - t, 1),
          "summary": summary[-1] if summary else None, "tail": tail}


# ------------------------------------------------------------------------------------------------
# Driver.

def _run_section(name, tiny, result_path):
  fn = globals()["section_" + name]
  try:
    res = {"ok": True, "result": fn(tiny)}
  except Exception as e:
    res = {"ok": False, "error": f"{type(e).__name__}: {e}"[:2000], "traceback": traceback.format_exc()[-4000:]}
  res["peak_device_mb"] = _peak_mb()
  with open(result_path, "w") as f:
    json.dump(res, f, indent=1, default=str)


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--out", default="/tmp/device_check.json")
  ap.add_argument("--tiny", action="store_true", help="tiny shapes and configs (a CPU smoke test)")
  ap.add_argument("--budget", type=float, default=450.0, help="seconds for all sections together")
  ap.add_argument("--sections", default=",".join(n for n, _ in SECTIONS))
  ap.add_argument("--section", help=argparse.SUPPRESS)
  ap.add_argument("--result", help=argparse.SUPPRESS)
  args = ap.parse_args(argv)
  if args.section:
    from mambakd_jax.compile_cache import enable_compilation_cache
    enable_compilation_cache()
    return _run_section(args.section, args.tiny, args.result)

  wanted = [s.strip() for s in args.sections.split(",") if s.strip()]
  caps = dict(SECTIONS)
  unknown = [s for s in wanted if s not in caps]
  if unknown:
    ap.error(f"unknown sections {unknown}; choose from {list(caps)}")
  report = {"started": time.strftime("%Y-%m-%d %H:%M:%S"), "tiny": args.tiny, "budget_s": args.budget,
            "command": " ".join([os.path.basename(sys.executable)] + sys.argv), "sections": {}}
  t_end = time.perf_counter() + args.budget
  os.makedirs(os.path.dirname(os.path.abspath(args.out)) or ".", exist_ok=True)
  for name in wanted:
    left = t_end - time.perf_counter()
    if left < 10:
      report["sections"][name] = {"ok": False, "error": "skipped: global budget spent"}
      continue
    timeout = min(caps[name] * (3 if args.tiny else 1) + (20 if name == "tests" else 0), left)
    result = os.path.join(os.path.dirname(os.path.abspath(args.out)), f".device_check_{name}.json")
    if os.path.exists(result):
      os.remove(result)
    cmd = [sys.executable, os.path.abspath(__file__), "--section", name, "--result", result]
    cmd += ["--tiny"] if args.tiny else []
    print(f"== {name} (cap {timeout:.0f}s)", flush=True)
    t = time.perf_counter()
    try:
      proc = subprocess.run(cmd, cwd=ROOT, timeout=timeout, capture_output=True, text=True)
      sys.stdout.write(proc.stdout[-4000:])
      rc, err_tail = proc.returncode, proc.stderr[-3000:]
    except subprocess.TimeoutExpired as e:
      rc, err_tail = None, f"timed out after {timeout:.0f}s"
      out = e.stdout.decode() if isinstance(e.stdout, bytes) else (e.stdout or "")
      sys.stdout.write(out[-2000:])
    entry = {"ok": False}
    if os.path.exists(result):
      with open(result) as f:
        entry = json.load(f)
      os.remove(result)
    else:
      entry["error"] = f"no result (returncode {rc}): {err_tail}"
    entry["wall_s"] = round(time.perf_counter() - t, 1)
    report["sections"][name] = entry
    print(f"== {name}: {'ok' if entry.get('ok') else 'FAILED'} in {entry['wall_s']}s", flush=True)
    report["finished"] = time.strftime("%Y-%m-%d %H:%M:%S")
    with open(args.out, "w") as f:
      json.dump(report, f, indent=1, default=str)
  env = report["sections"].get("env", {}).get("result", {})
  report["device"] = env.get("device_kind")
  with open(args.out, "w") as f:
    json.dump(report, f, indent=1, default=str)
  print(f"wrote {args.out}: " + ", ".join(f"{k} {'ok' if v.get('ok') else 'FAILED'}"
                                          for k, v in report["sections"].items()))


if __name__ == "__main__":
  main()
