"""The real training steps side by side: compile time, step time, peak host memory, roofline.

  python benchmarks/steps.py                      # demo: teacher / student-h train steps, student-h KD step
  python benchmarks/steps.py --scale tiny --batches 2
  python benchmarks/steps.py --variants baseline,current --steps teacher

Each (variant, step) runs in a fresh subprocess with the persistent compilation cache off, so compile
time and peak RSS (ru_maxrss of that process) are its own. A step is the function the training loop
jits (`train.step.make_step`, alone or with the KD method, optimizer included) on the
first `--batches` batches of the training sampler; every capacity rung those batches use is
compiled (lazily, as in training) and the step time is the mean over the batches of the best of
`--repeats` runs. Variants:

  baseline:   one static capacity (config.data.capacity_buckets = []), one MambaBlock per
              direction (backbone3d.stack_directions = False) and the pure-JAX "fused" scan:
              the code before capacity buckets.
  fused_scan: the configs as they are, with the pure-JAX "fused" scan instead of the native CPU
              kernel (ops/scan_cpu.py) that "auto" picks on CPU since 2026-12-20.
  current:    the configs as they are (the process with mambakd_jax.hostmem's glibc malloc tunables,
              as `python -m mambakd_jax.main` runs).
  default_malloc: the configs as they are in a process with glibc's default malloc (before
              hostmem: freed step buffers go back to the kernel and fault in again).
  stacked:    the configs as they are with backbone3d.stack_directions = True (each Mamba layer's x / y
              passes as one nn.scan over stacked parameters: fewer kernels to compile).
  llvm_o1:    the configs as they are, XLA:CPU's kernels compiled at LLVM -O1 instead of XLA's
              default -O2 (XLA_FLAGS=--xla_backend_optimization_level=1 in the child).
  mlir_emitters: the configs as they are, the steps compiled with XLA:CPU's default MLIR fusion
              emitters (MAMBAKD_XLA_CPU_FLAGS=0 in the child).
  llvm_ir:    the configs as they are, the steps compiled with the LLVM IR emitter of
              mambakd_jax/xla_flags.py's training options, with --cache too (MAMBAKD_XLA_CPU_FLAGS=1).
  "current" compiles the steps as the pipeline does: without --cache as steps that run in the process
  that compiles them (the LLVM IR emitter on CPU), with --cache as steps a child process compiles for the
  run to load (`loaded=True`: XLA's default emitters; the second run of the command loads them).
  fast_compile, vec512, onednn: the configs as they are, with one more XLA:CPU flag in the child's
              XLA_FLAGS (XLA_FLAG_VARIANTS: the opt preset FAST_COMPILE, LLVM's preferred vector width
              512 instead of 256, oneDNN thunks for dots and convolutions).

--cache DIR: the children use the persistent compilation cache in DIR instead of none; run the same
command twice and the second run's compile column is the time to load the executables, with the
number of cache hits and misses in each row ("every demo executable loads from the cache").

Each row also gives the step's kernel (system) CPU time and minor page faults per run, and the cores
busy: the process's CPU seconds (user + system) per wall second of a run (at most the core count).

--profile DIR: after timing, each child traces 2 more runs of its step (jax.profiler, perfetto
trace and HLO under DIR/<step>_<variant>) and prints where the op time went, by op kind and by
the module path / jax primitive of each op.

Roofline: FLOPs and bytes accessed of each compiled step from XLA's cost analysis, the achieved
GFLOP/s and GB/s, next to this machine's measured f32 matmul peak and copy bandwidth (both measured
in the parent process with all cores). XLA:CPU's byte counts are the operands' sizes per HLO op, an
upper bound on DRAM traffic (fused kernels keep much of it in cache).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
sys.path.insert(0, ROOT)
from mambakd_jax.bench import host  # noqa: E402

STEPS = ("teacher", "student", "kd")
XLA_FLAG_VARIANTS = {
    "llvm_o1": "--xla_backend_optimization_level=1",
    "fast_compile": "--xla_cpu_opt_preset=CPU_OPT_PRESET_FAST_COMPILE",
    "vec512": "--xla_cpu_prefer_vector_width=512",
    "onednn": "--xla_cpu_use_onednn=true",
}
VARIANTS = ("baseline", "fused_scan", "current", "default_malloc", "stacked", "mlir_emitters",
            "llvm_ir") + tuple(XLA_FLAG_VARIANTS)


def _apply_variant(cfg, variant: str) -> None:
  if variant == "baseline":
    cfg.data.capacity_buckets = []
    cfg.model.backbone3d.stack_directions = False
    cfg.model.backbone3d.scan_method = "fused"
  elif variant == "fused_scan":
    cfg.model.backbone3d.scan_method = "fused"
  elif variant == "stacked":
    cfg.model.backbone3d.stack_directions = True
  elif variant not in ("current", "default_malloc", "mlir_emitters", "llvm_ir") + tuple(XLA_FLAG_VARIANTS):
    raise ValueError(f"unknown variant {variant!r}; choose from {VARIANTS}")


def _cost(compiled) -> dict:
  try:
    ca = compiled.cost_analysis()
    ca = ca[0] if isinstance(ca, (list, tuple)) else ca
    return {"flops": float(ca.get("flops", 0.0)), "bytes": float(ca.get("bytes accessed", 0.0))}
  except Exception:  # cost analysis is best effort on some backends
    return {"flops": 0.0, "bytes": 0.0}


def _object_count(compiled):
  """[object files, linked object files] of a compiled executable (a list of them for a composed
  step); a loaded cache entry serializes without its objects (0)."""
  from mambakd_jax.compile_cache import linked_object_count, object_count
  if hasattr(compiled, "objects"):
    return compiled.objects()
  try:
    ser = compiled.runtime_executable().serialize()
    return [object_count(ser), linked_object_count(ser)]
  except Exception:
    return None


class _Composed:
  """`kd(state, teacher_forward(t_vars, batch), batch)` with jit-like lower/compile (both parts)."""

  def __init__(self, t_fwd, kd):
    self.t_fwd, self.kd = t_fwd, kd

  def lower(self, state, t_vars, batch):
    return _ComposedLowered(self, state, t_vars, batch)


class _ComposedLowered:
  def __init__(self, c, state, t_vars, batch):
    import jax
    self.t_low = c.t_fwd.lower(t_vars, batch)
    t_out = jax.eval_shape(c.t_fwd, t_vars, batch)
    self.k_low = c.kd.lower(state, t_out, batch)

  def compile(self):
    return _ComposedCompiled(self.t_low.compile(), self.k_low.compile())


class _ComposedCompiled:
  def __init__(self, t, k):
    self.t, self.k = t, k

  def __call__(self, state, t_vars, batch):
    return self.k(state, self.t(t_vars, batch), batch)

  def cost_analysis(self):
    a, b = _cost(self.t), _cost(self.k)
    return {"flops": a["flops"] + b["flops"], "bytes accessed": a["bytes"] + b["bytes"]}

  def objects(self):
    return [_object_count(self.t), _object_count(self.k)]


def top_ops(trace_dir: str, top: int = 20) -> dict:
  """Self time (ms, summed over the trace) of the XLA ops in the perfetto trace under trace_dir,
  grouped by op kind (the HLO name without its number) and by the module path (first 3 levels)
  and the jax primitive the op's metadata names (from the hlo_*.txt beside the trace; primitives
  indented): {"by_kind": [(kind, ms, count)], "by_source": [(path or primitive, ms, count)],
  "op_ms": total}. Nested events (while / cond bodies)
  count only their own time."""
  import collections
  import glob
  import gzip
  import re
  paths = glob.glob(os.path.join(trace_dir, "**", "perfetto_trace.json.gz"), recursive=True)
  if not paths:
    return {}
  where = {}  # op name -> (module path, primitive) from the op_name metadata
  for hp in glob.glob(os.path.join(trace_dir, "hlo_*.txt")):
    with open(hp) as f:
      for line in f:
        m = re.match(r"\s*(?:ROOT )?%?([\w.-]+) = .*op_name=\"([^\"]+)\"", line)
        if m:
          parts = [q for q in m.group(2).split("/") if q and not q.startswith(("jit(", "jvp(", "transpose("))
                   and q not in ("while", "body", "cond", "branch_0_fun", "branch_1_fun", "checkpoint", "remat")]
          mods = [q for q in parts[:-1] if not q.startswith(("vmap(", "pjit(", "custom_vjp"))]
          where[m.group(1)] = ("/".join(mods[:3]) or "-", parts[-1] if parts else "?")
  with gzip.open(sorted(paths)[-1], "rt") as f:
    events = json.load(f)
  events = events.get("traceEvents", events) if isinstance(events, dict) else events
  threads = collections.defaultdict(list)
  for e in events:
    if e.get("ph") == "X" and "dur" in e and "hlo_op" in e.get("args", {}):
      threads[(e.get("pid"), e.get("tid"))].append(e)
  kind_ms, kind_n, src_ms, src_n = (collections.Counter() for _ in range(4))
  for es in threads.values():
    es.sort(key=lambda e: (e["ts"], -e["dur"]))
    stack, child_us = [], collections.Counter()
    for i, e in enumerate(es):
      while stack and es[stack[-1]]["ts"] + es[stack[-1]]["dur"] <= e["ts"]:
        stack.pop()
      if stack:
        child_us[stack[-1]] += e["dur"]
      stack.append(i)
    for i, e in enumerate(es):
      ms = (e["dur"] - child_us[i]) / 1e3
      name = e["args"]["hlo_op"]
      kind = re.sub(r"\.\d+$", "", name)
      kind_ms[kind] += ms
      kind_n[kind] += 1
      mod, prim = where.get(name, ("?", "?"))
      for key in (mod, "  " + prim):  # module paths, and primitives (indented)
        src_ms[key] += ms
        src_n[key] += 1
  return {"op_ms": round(sum(kind_ms.values()), 1),
          "by_kind": [(k, round(v, 1), kind_n[k]) for k, v in kind_ms.most_common(top)],
          "by_source": [(k, round(v, 1), src_n[k]) for k, v in src_ms.most_common(2 * top)]}


def child(step: str, variant: str, scale: str, student: str, batches: int, repeats: int, workdir: str,
          profile: str = "", cache: str = "") -> dict:
  """One measurement (runs in its own process)."""
  import jax
  events = {"hits": 0, "misses": 0}
  if cache:
    from mambakd_jax.compile_cache import enable_compilation_cache

    def count(event, **kwargs):
      if event == "/jax/compilation_cache/cache_hits":
        events["hits"] += 1
      elif event == "/jax/compilation_cache/cache_misses":
        events["misses"] += 1
    jax.monitoring.register_event_listener(count)
    enable_compilation_cache(cache)
  import jax.numpy as jnp
  import numpy as np
  from mambakd_jax.models.initialize import fast_init
  from mambakd_jax.train import loop
  from mambakd_jax.pipeline import datasets, load_config_file, example_batch
  from mambakd_jax.xla_flags import train_compiler_options
  opts = train_compiler_options(loaded=bool(cache))   # as the pipeline: --cache = steps a child compiles

  t_cfg = load_config_file("teacher", scale)
  s_cfg = load_config_file(student, scale)
  for c in (t_cfg, s_cfg):
    _apply_variant(c, variant)
  cfg = t_cfg if step == "teacher" else s_cfg
  train_ds, _ = datasets(cfg, os.path.join(workdir, scale))
  sampler = loop.StepSampler(train_ds, int(cfg.train.batch_size), seed=int(cfg.train.seed))
  host_batches = [sampler.batch(s)[1] for s in range(batches)]
  fns = loop.detector_fns(cfg)
  ex = example_batch(train_ds)
  total = 1000
  rng = jax.random.PRNGKey(0)
  variables = fns.init(rng, ex)
  if step in ("teacher", "student"):
    state = loop.create_state(cfg.train, variables, total, rng)
    from mambakd_jax.train import step as train_step
    fn = jax.jit(train_step.make_step(fns, loop.lr_schedule(cfg.train, total)), donate_argnums=(),
                 compiler_options=opts)
    args_of = lambda b: (state, b)
  else:
    from mambakd_jax.distill import registry
    from mambakd_jax.train import step as train_step
    t_fns = loop.detector_fns(t_cfg)
    t_vars = t_fns.init(jax.random.PRNGKey(1), ex)
    t_shape = jax.eval_shape(lambda v, b: t_fns.apply(v, b, False, None)[0], t_vars, ex)
    kd = registry.build_kd_method(s_cfg, t_cfg, t_fns, t_shape)
    kd_params = fast_init(lambda sv, tv, b, r: train_step.init_kd_params(kd, fns, sv, t_fns, tv, b, r))(
        variables, t_vars, ex, rng)
    state = loop.create_state(s_cfg.train, variables, total, rng, {kd.param_key: kd_params})
    lr_fn = loop.lr_schedule(s_cfg.train, total)
    if variant == "baseline":  # one executable: teacher forward + student step
      fn = jax.jit(train_step.make_step(fns, lr_fn, kd, teacher_fns=t_fns), compiler_options=opts)
      args_of = lambda b: (state, t_vars, b)
    else:  # as the pipeline: the teacher forward and the student's step, two executables
      t_fwd = jax.jit(train_step.teacher_forward(t_fns), compiler_options=opts)
      fn = _Composed(t_fwd, jax.jit(train_step.make_step(fns, lr_fn, kd), compiler_options=opts))
      args_of = lambda b: (state, t_vars, b)

  rungs = {}
  sys_s, faults, busy = [], [], []   # per timed run: kernel CPU seconds, minor page faults, cores busy
  for hb in host_batches:
    v = int(hb["voxel_coords"].shape[1])
    jb = {k: jnp.asarray(x) for k, x in hb.items()}
    if v not in rungs:
      t0 = time.perf_counter()
      lowered = fn.lower(*args_of(jb))
      t1 = time.perf_counter()
      compiled = lowered.compile()
      t2 = time.perf_counter()
      rungs[v] = {"compiled": compiled, "trace_s": t1 - t0, "compile_s": t2 - t1, "times": [],
                  "cost": _cost(compiled), "objects": _object_count(compiled)}
      jax.block_until_ready(compiled(*args_of(jb)))
    r = rungs[v]
    best = float("inf")
    for _ in range(repeats):
      u0 = resource.getrusage(resource.RUSAGE_SELF)
      t0 = time.perf_counter()
      jax.block_until_ready(r["compiled"](*args_of(jb)))
      wall = time.perf_counter() - t0
      best = min(best, wall)
      u1 = resource.getrusage(resource.RUSAGE_SELF)
      sys_s.append(u1.ru_stime - u0.ru_stime)
      busy.append((u1.ru_utime - u0.ru_utime + u1.ru_stime - u0.ru_stime) / wall)
      faults.append(u1.ru_minflt - u0.ru_minflt)
    r["times"].append(best)
  ops = []
  if profile:
    out = os.path.join(profile, f"{step}_{variant}")
    last = next(iter(rungs.values()))["compiled"]
    parts = [last.t, last.k] if isinstance(last, _ComposedCompiled) else [last]
    os.makedirs(out, exist_ok=True)
    for i, part in enumerate(parts):  # op name -> module path, for reading the trace
      with open(os.path.join(out, f"hlo_{i}.txt"), "w") as f:
        f.write(part.as_text())
    with jax.profiler.trace(out, create_perfetto_trace=True):
      for _ in range(2):
        jax.block_until_ready(last(*args_of(jb)))
    ops = top_ops(out)
  per_batch = [t for r in rungs.values() for t in r["times"]]
  step_s = float(np.mean(per_batch))
  flops = float(np.mean([r["cost"]["flops"] for r in rungs.values() for _ in r["times"]]))
  nbytes = float(np.mean([r["cost"]["bytes"] for r in rungs.values() for _ in r["times"]]))
  return {
      "step": step, "variant": variant, "scale": scale, "model": "teacher" if step == "teacher" else student,
      "batch_size": int(cfg.train.batch_size), "batches": batches,
      "real_voxels_per_batch": [int(np.asarray(hb["voxel_mask"]).sum()) for hb in host_batches],
      "rungs": {str(v): {"trace_s": round(r["trace_s"], 1), "compile_s": round(r["compile_s"], 1),
                         "step_s": [round(t, 3) for t in r["times"]], "objects": r["objects"],
                         "gflop": round(r["cost"]["flops"] / 1e9, 2), "gbyte": round(r["cost"]["bytes"] / 1e9, 2)}
                for v, r in rungs.items()},
      "step_s": round(step_s, 3),
      "compile_s_max": round(max(r["trace_s"] + r["compile_s"] for r in rungs.values()), 1),
      "achieved_gflops": round(flops / step_s / 1e9, 2), "achieved_gbs": round(nbytes / step_s / 1e9, 2),
      "peak_rss_gb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6, 2),
      "sys_s": round(float(np.mean(sys_s)), 3), "minor_faults": int(np.mean(faults)),
      "cores_busy": round(float(np.mean(busy)), 2),
      "glibc_tunables": os.environ.get("GLIBC_TUNABLES", ""),
      "cache": {"dir": cache, **events} if cache else None,
      "top_ops": ops,
  }


def machine_limits() -> dict:
  """Measured f32 matmul GFLOP/s and copy GB/s (read + write) with all cores."""
  import jax
  import jax.numpy as jnp
  n = 2048
  a = jnp.ones((n, n), jnp.float32)
  mm = jax.jit(lambda x: x @ x)
  jax.block_until_ready(mm(a))
  best = min(_timed(mm, a) for _ in range(5))
  x = jnp.ones((64 * 1024 * 1024,), jnp.float32)  # 256 MiB
  cp = jax.jit(lambda v: v * 1.0001)
  jax.block_until_ready(cp(x))
  best_cp = min(_timed(cp, x) for _ in range(5))
  return {"matmul_gflops": round(2 * n ** 3 / best / 1e9, 1), "copy_gbs": round(2 * x.nbytes / best_cp / 1e9, 1)}


def _timed(fn, x) -> float:
  import jax
  t = time.perf_counter()
  jax.block_until_ready(fn(x))
  return time.perf_counter() - t


def main() -> None:
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--scale", default="demo")
  ap.add_argument("--student", default="student_h")
  ap.add_argument("--steps", default=",".join(STEPS))
  ap.add_argument("--variants", default=",".join(VARIANTS))
  ap.add_argument("--batches", type=int, default=4)
  ap.add_argument("--repeats", type=int, default=2)
  ap.add_argument("--workdir", default="/tmp/mambakd_bench_steps")
  ap.add_argument("--json", default="", help="also write all rows to this JSON file")
  ap.add_argument("--profile", default="", help="trace each step into this folder; print its top ops")
  ap.add_argument("--cache", default="", help="persistent compilation cache folder for the children (default: none)")
  ap.add_argument("--child", default="", help=argparse.SUPPRESS)
  args = ap.parse_args()
  if args.child:
    step, variant = args.child.split(":")
    print("RESULT " + json.dumps(child(step, variant, args.scale, args.student, args.batches, args.repeats,
                                       args.workdir, args.profile, args.cache)), flush=True)
    return
  import jax
  lim = machine_limits()
  print(f"machine: {host.describe()} | jax {jax.__version__} on "
        f"{jax.devices()[0].platform} | load avg {os.getloadavg()[0]:.1f} | f32 matmul "
        f"{lim['matmul_gflops']} GFLOP/s, copy {lim['copy_gbs']} GB/s", flush=True)
  rows = []
  env = dict(os.environ, MAMBAKD_XLA_CACHE="", MAMBAKD_NO_PROGRESS="1")
  for step in [s.strip() for s in args.steps.split(",") if s.strip()]:
    for variant in [v.strip() for v in args.variants.split(",") if v.strip()]:
      cmd = [sys.executable, os.path.abspath(__file__), "--child", f"{step}:{variant}", "--scale", args.scale,
             "--student", args.student, "--batches", str(args.batches), "--repeats", str(args.repeats),
             "--workdir", args.workdir] + (["--profile", os.path.abspath(args.profile)] if args.profile else []) \
          + (["--cache", os.path.abspath(args.cache)] if args.cache else [])
      c_env = dict(env)
      if variant in XLA_FLAG_VARIANTS:
        c_env["XLA_FLAGS"] = (c_env.get("XLA_FLAGS", "") + " " + XLA_FLAG_VARIANTS[variant]).strip()
      if variant in ("mlir_emitters", "llvm_ir"):
        from mambakd_jax.xla_flags import OPT_OUT as XLA_OPT_OUT
        c_env[XLA_OPT_OUT] = "0" if variant == "mlir_emitters" else "1"
      if variant == "default_malloc":
        c_env.pop("GLIBC_TUNABLES", None)
        from mambakd_jax.hostmem import OPT_OUT
        c_env[OPT_OUT] = "0"
      p = subprocess.run(cmd, env=c_env, capture_output=True, text=True)
      line = [l for l in p.stdout.splitlines() if l.startswith("RESULT ")]
      if p.returncode != 0 or not line:
        print(f"{step:8s} {variant:14s} FAILED (rc {p.returncode}): {p.stderr.strip().splitlines()[-1:]}", flush=True)
        continue
      r = json.loads(line[0][len("RESULT "):])
      r["machine"] = lim
      rows.append(r)
      pct = 100 * r["achieved_gflops"] / lim["matmul_gflops"] if lim["matmul_gflops"] else 0.0
      print(f"{step:8s} {variant:14s} step {r['step_s']:7.3f} s | compile <= {r['compile_s_max']:6.1f} s | "
            f"peak RSS {r['peak_rss_gb']:5.2f} GB | sys {r['sys_s']:.2f} s, {r['minor_faults']} faults | "
            f"{r['cores_busy']:.2f} cores busy | rungs {sorted(int(v) for v in r['rungs'])} | "
            f"{r['achieved_gflops']:6.2f} GFLOP/s ({pct:.1f} % of matmul peak), {r['achieved_gbs']:6.2f} GB/s | "
            f"objects {[v['objects'] for v in r['rungs'].values()]}"
            + (f" | cache hits {r['cache']['hits']}, misses {r['cache']['misses']}" if r.get("cache") else ""), flush=True)
      ops = r.get("top_ops") or {}
      if ops:
        print(f"    profile: {ops['op_ms']:.0f} ms of op self time over 2 runs; by op kind | by module / primitive")
        kinds = ops["by_kind"] + [("", 0.0, 0)] * (len(ops["by_source"]) - len(ops["by_kind"]))
        for (k, kms, kn), (w, wms, wn) in zip(kinds, ops["by_source"]):
          print(f"    {kms:8.1f} ms x{kn:<6d} {k[:34]:34s} | {wms:8.1f} ms x{wn:<6d} {w[:40]}", flush=True)
  by = {(r["step"], r["variant"]): r for r in rows}
  for step in STEPS:
    for base in ("baseline", "fused_scan", "default_malloc", "stacked", "mlir_emitters", "llvm_ir") + tuple(XLA_FLAG_VARIANTS):
      if (step, base) in by and (step, "current") in by:
        b, c = by[(step, base)], by[(step, "current")]
        print(f"{step:8s} current vs {base}: speed-up {b['step_s'] / c['step_s']:.2f}x, compile "
              f"{b['compile_s_max']:.0f} -> {c['compile_s_max']:.0f} s")
  if args.json:
    from mambakd_jax.fileio import write_json
    write_json(args.json, rows, indent=1)


if __name__ == "__main__":
  from mambakd_jax.hostmem import reexec_with_malloc_tunables
  reexec_with_malloc_tunables()
  main()
