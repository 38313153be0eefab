"""One demo step timed on two commits, interleaved: BASE (from a temporary git worktree, its own code
and benchmark script) and the working tree, alternately for --rounds rounds.

    python benchmarks/commits.py --base a1577e8 --steps student,kd --rounds 3

Each measurement is one `benchmarks/steps.py --child` process (the loop's jitted step, optimizer
included, on the first batch of the demo sampler; best of --repeats runs). Rounds alternate the two
versions so that a drift of the machine's speed (shared VMs drift by up to ~1.5x within minutes)
hits both alike; the ratio of each round's pair and the median over rounds are printed. Each
version has its own persistent XLA cache under --cache, so only the first round of each compiles
(its compile time is printed) and later rounds load the executables.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)


def _git(*args: str, cwd: str = REPO) -> str:
  return subprocess.run(["git", *args], cwd=cwd, check=True, capture_output=True, text=True).stdout.strip()


def measure(tree: str, step: str, cache: str, args) -> dict:
  argv = [os.path.join(tree, "benchmarks", "steps.py"), "--child", f"{step}:current", "--scale", args.scale,
          "--student", args.student, "--batches", "1", "--repeats", str(args.repeats), "--workdir", args.workdir]
  # steps.py's child compiles without the persistent cache; this turns it on first.
  code = ("import runpy, sys; from mambakd_jax.compile_cache import enable_compilation_cache; "
          f"enable_compilation_cache(); sys.argv = {argv!r}; runpy.run_path(sys.argv[0], run_name='__main__')")
  cmd = [sys.executable, "-c", code]
  env = dict(os.environ, PYTHONPATH=tree, MAMBAKD_XLA_CACHE=cache, MAMBAKD_NO_PROGRESS="1")
  p = subprocess.run(cmd, cwd=tree, env=env, capture_output=True, text=True)
  line = [l for l in p.stdout.splitlines() if l.startswith("RESULT ")]
  if p.returncode != 0 or not line:
    raise RuntimeError(f"{tree} {step} failed (rc {p.returncode}): {p.stderr.strip().splitlines()[-3:]}")
  return json.loads(line[-1][len("RESULT "):])


def main() -> None:
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--base", required=True, help="the commit to compare the working tree against")
  ap.add_argument("--steps", default="student,kd", help="comma-separated: student, kd, teacher")
  ap.add_argument("--rounds", type=int, default=3)
  ap.add_argument("--repeats", type=int, default=5)
  ap.add_argument("--scale", default="demo")
  ap.add_argument("--student", default="student_h")
  ap.add_argument("--workdir", default="/tmp/mambakd_bench_steps")
  ap.add_argument("--cache", default="", help="persistent XLA caches (default: a new temporary folder)")
  ap.add_argument("--json", default="", help="also write every measurement to this JSON file")
  args = ap.parse_args()
  from mambakd_jax.bench import host
  base = _git("rev-parse", "--short", args.base)
  head = _git("rev-parse", "--short", "HEAD") + ("" if not _git("status", "--porcelain", "--", "mambakd_jax")
                                                 else "+changes")
  cache = args.cache or tempfile.mkdtemp(prefix="mambakd_commits_cache.")
  tree = tempfile.mkdtemp(prefix="mambakd_base.")
  _git("worktree", "add", "-q", "--detach", tree, base)
  print(f"machine: {host.describe()} | base {base} | head {head} | {args.rounds} rounds, best of "
        f"{args.repeats} per measurement", flush=True)
  rows = []
  try:
    for step in [s.strip() for s in args.steps.split(",") if s.strip()]:
      times = {base: [], head: []}
      for rnd in range(args.rounds):
        pair = {}
        for name, where in ((base, tree), (head, REPO)):
          r = measure(where, step, os.path.join(cache, name), args)
          pair[name] = r
          times[name].append(r["step_s"])
          rows.append({"step": step, "version": name, "round": rnd, **r})
        print(f"{step:8s} round {rnd}: {base} {pair[base]['step_s']:.3f} s, {head} {pair[head]['step_s']:.3f} s"
              f" -> {pair[base]['step_s'] / pair[head]['step_s']:.2f}x"
              + (f" | compile {pair[base]['compile_s_max']:.0f} vs {pair[head]['compile_s_max']:.0f} s, peak RSS "
                 f"{pair[base]['peak_rss_gb']:.2f} vs {pair[head]['peak_rss_gb']:.2f} GB" if rnd == 0 else ""),
              flush=True)
      mb, mh = statistics.median(times[base]), statistics.median(times[head])
      ratios = [b / h for b, h in zip(times[base], times[head])]
      print(f"{step:8s} median {base} {mb:.3f} s, {head} {mh:.3f} s: {mb / mh:.2f}x faster "
            f"(per-round ratios {', '.join(f'{q:.2f}' for q in ratios)})", flush=True)
  finally:
    _git("worktree", "remove", "--force", tree)
    shutil.rmtree(tree, ignore_errors=True)
    if args.json:
      with open(args.json, "w") as f:
        json.dump({"base": base, "head": head, "host": host.cpu_info(), "rows": rows}, f, indent=1)


if __name__ == "__main__":
  main()
