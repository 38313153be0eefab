r"""Runs N processes of one multi-process job on this machine (coordinator on 127.0.0.1).

  python -m mambakd_jax.launch --processes 2 -- --config configs/student_h.py:tiny --mode train
  python -m mambakd_jax.launch --processes 4 --timeout 3600 -- --config configs/teacher.py --mode train

Everything after `--` goes to `python -m mambakd_jax.main` (or to `--module` / `--script`). Each
process gets JAX_COORDINATOR_ADDRESS=127.0.0.1:<free port>, JAX_NUM_PROCESSES, JAX_PROCESS_ID and
JAX_CPU_COLLECTIVES_IMPLEMENTATION=gloo (cross-process collectives on CPU), which
`train/sharding.py: maybe_initialize_distributed` (called by main) turns into
`jax.distributed.initialize`. Process 0's stdout is the launcher's stdout (main's JSON line); the
other processes' output goes to stderr, or to `--log_dir/process_<i>.log`.

Bounded: when one process fails, the others are stopped (SIGTERM, then SIGKILL after --grace
seconds) and the launcher exits with the failed process's status (128 + signal for a signal);
--timeout stops all of them and exits 124. SIGINT / SIGTERM are forwarded to every process. On
Linux the processes also die with the launcher. Clusters (SLURM, several hosts): README "Multi-host".
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import time
from typing import List, Optional, Sequence

EXIT_TIMEOUT = 124


def free_port(host: str = "127.0.0.1") -> int:
  """A TCP port nobody listens on right now (the coordinator binds it moments later)."""
  with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
    s.bind((host, 0))
    return int(s.getsockname()[1])


def process_env(base: dict, process_id: int, num_processes: int, coordinator: str) -> dict:
  env = dict(base)
  env["JAX_COORDINATOR_ADDRESS"] = coordinator
  env["JAX_NUM_PROCESSES"] = str(num_processes)
  env["JAX_PROCESS_ID"] = str(process_id)
  env.setdefault("JAX_CPU_COLLECTIVES_IMPLEMENTATION", "gloo")
  return env


def _die_with_parent() -> None:
  """Child side (Linux): SIGKILL when the launcher dies, so no orphan waits in a collective."""
  try:
    import ctypes  # pylint: disable=g-import-not-at-top
    ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)   # PR_SET_PDEATHSIG
  except (OSError, AttributeError):
    pass


def _status(rc: int) -> int:
  return 128 - rc if rc < 0 else rc


def _stop(procs: Sequence[subprocess.Popen], grace: float, sig: int = signal.SIGTERM) -> None:
  for p in procs:
    if p.poll() is None:
      try:
        p.send_signal(sig)
      except ProcessLookupError:
        pass
  deadline = time.monotonic() + grace
  for p in procs:
    try:
      p.wait(timeout=max(0.0, deadline - time.monotonic()))
    except subprocess.TimeoutExpired:
      p.kill()
      p.wait()


def launch(command: Sequence[str], num_processes: int, *, timeout: Optional[float] = None,
           grace: float = 10.0, log_dir: Optional[str] = None, port: Optional[int] = None,
           env: Optional[dict] = None, poll: float = 0.1) -> int:
  """Starts `command` (an argv list) `num_processes` times as one job; returns the exit status."""
  if num_processes < 1:
    raise ValueError(f"--processes must be >= 1, got {num_processes}")
  coordinator = f"127.0.0.1:{port or free_port()}"
  base = dict(os.environ if env is None else env)
  procs: List[subprocess.Popen] = []
  files = []
  received: List[int] = []

  def forward(signum, _frame):
    received.append(signum)
    for p in procs:
      if p.poll() is None:
        try:
          p.send_signal(signum)
        except ProcessLookupError:
          pass

  old = {s: signal.signal(s, forward) for s in (signal.SIGINT, signal.SIGTERM)}
  try:
    for i in range(num_processes):
      out = err = None
      if log_dir:
        os.makedirs(log_dir, exist_ok=True)
        f = open(os.path.join(log_dir, f"process_{i}.log"), "w")
        files.append(f)
        err = f
        out = None if i == 0 else f
      elif i > 0:
        out = sys.stderr
      procs.append(subprocess.Popen(list(command), env=process_env(base, i, num_processes, coordinator),
                                    stdout=out, stderr=err, preexec_fn=_die_with_parent if
                                    sys.platform.startswith("linux") else None))
    deadline = None if not timeout else time.monotonic() + float(timeout)
    while True:
      codes = [p.poll() for p in procs]
      failed = [c for c in codes if c is not None and c != 0]
      if failed:
        _stop(procs, grace)
        return _status(failed[0])
      if received and all(c is not None for c in codes):
        return 128 + received[0]
      if all(c == 0 for c in codes):
        return 0
      if deadline is not None and time.monotonic() > deadline:
        print(f"launch: timeout after {timeout:g}s, stopping {num_processes} processes", file=sys.stderr,
              flush=True)
        _stop(procs, grace)
        return EXIT_TIMEOUT
      time.sleep(poll)
  finally:
    if any(p.poll() is None for p in procs):
      _stop(procs, grace, signal.SIGKILL)
    for s, h in old.items():
      signal.signal(s, h)
    for f in files:
      f.close()


def main(argv: Optional[Sequence[str]] = None) -> int:
  argv = list(sys.argv[1:] if argv is None else argv)
  rest: List[str] = []
  if "--" in argv:
    i = argv.index("--")
    argv, rest = argv[:i], argv[i + 1:]
  ap = argparse.ArgumentParser(prog="python -m mambakd_jax.launch",
                               description="N processes of one job on this machine (see the module docstring).")
  ap.add_argument("--processes", type=int, required=True, help="number of processes")
  ap.add_argument("--timeout", type=float, default=0, help="seconds before all are stopped (0: none)")
  ap.add_argument("--grace", type=float, default=10.0, help="seconds between SIGTERM and SIGKILL")
  ap.add_argument("--log_dir", default=None, help="per-process logs (default: stderr)")
  ap.add_argument("--port", type=int, default=None, help="coordinator port (default: a free one)")
  ap.add_argument("--module", default="mambakd_jax.main", help="python -m MODULE to run")
  ap.add_argument("--script", default=None, help="a Python file to run instead of --module")
  a = ap.parse_args(argv)
  if a.processes < 1:
    ap.error(f"--processes must be >= 1, got {a.processes}")
  command = [sys.executable] + ([a.script] if a.script else ["-m", a.module]) + rest
  return launch(command, a.processes, timeout=a.timeout or None, grace=a.grace, log_dir=a.log_dir,
                port=a.port)


if __name__ == "__main__":
  from mambakd_jax.hostmem import reexec_with_malloc_tunables
  reexec_with_malloc_tunables()
  sys.exit(main())
