"""Two real processes on this machine (jax.distributed over 127.0.0.1, gloo CPU collectives) through
`python -m mambakd_jax.launch`: plain training and distillation of a tiny stand-in detector
(tests/test_distill_step.py) via `run_loop`, with capacity buckets; one process is killed mid-run
and the job restarted. Reference: the same worker run as one process with the same global batch.

Checked: each process loads only its own rows of every global batch; the processes agree on the
bucket rung (the global batch's shapes equal the one-process run's at every step); the final
parameters of both processes equal the one-process parameters; the restart resumes in every
process from the same checkpoint; the checkpoints restore in a one-process reader.
Every subprocess has a timeout; the launcher stops the job when one process fails.
"""

import json
import os
import signal
import subprocess
import sys
import textwrap

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TESTS = os.path.dirname(os.path.abspath(__file__))

pytest.importorskip("mambakd_jax.data.buckets")

N_SAMPLES = 12
BATCH = 4
STEPS = 6

WORKER = textwrap.dedent("""
    import collections, json, os, signal, sys
    import numpy as np
    from mambakd_jax.compile_cache import enable_compilation_cache
    from mambakd_jax.train import sharding
    sharding.maybe_initialize_distributed()
    assert sharding.maybe_initialize_distributed()   # a second call (pipeline.run after main) is harmless
    enable_compilation_cache()   # the restarted job loads the killed job's executables
    import jax
    from test_distill_step import GRID, PCR, VOXEL, make_batch, standin_fns
    from mambakd_jax.config import make_config
    from mambakd_jax.data import buckets
    from mambakd_jax.train import loop
    from mambakd_jax.train.step import make_step

    out, workdir, steps, die = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4]
    pid, nproc = jax.process_index(), jax.process_count()
    N, V = %(n)d, 48
    SIZES = [40 if i %% 4 == 0 else 14 for i in range(N)]   # real voxels: rung 48 or 32

    class Samples:
      # Per-index deterministic samples, cut to capacity buckets like data/pipeline.Dataset.
      def __init__(self):
        self._ladders = ((32, V), (8, 8))
        self.loads = []
        self.stats = collections.Counter()   # a truncation counter: one per large sample
      def __len__(self):
        return N
      def get_item(self, i, epoch):
        self.loads.append(int(i))
        if die == f"{pid}:{len(self.loads)}":
          os.kill(os.getpid(), signal.SIGKILL)
        b = {k: v[0] for k, v in make_batch(1000 * epoch + int(i), b=1, v=V).items()}
        rng = np.random.default_rng([epoch, int(i)])
        n = SIZES[int(i)]
        self.stats["voxel_capacity_drops"] += int(n > 16)
        flat = rng.choice(int(np.prod(GRID)), size=n, replace=False)
        b["voxel_coords"][:] = 0
        b["voxel_coords"][:n] = np.stack(np.unravel_index(flat, GRID), -1)
        b["voxel_mask"][:] = np.arange(V) < n
        return b
      def get_batch(self, idx, epoch, rng):
        items = [self.get_item(i, epoch) for i in idx]
        return buckets.bucket_batch({k: np.stack([it[k] for it in items]) for k in items[0]}, *self._ladders)

    cfg = make_config("tiny")
    cfg.train.lr = 0.01
    cfg.train.ckpt_every_steps = 1
    cfg.train.keep_checkpoints = 20
    mesh = sharding.make_mesh(("data",))
    ex = make_batch(0, b=1, v=V)
    ds = Samples()
    report = {"process": pid, "processes": nproc, "devices": jax.device_count()}

    def traced(step, key):
      shapes = report.setdefault(key + "_shapes", [])
      def fn(*args):
        shapes.append(int(args[-1]["voxel_coords"].shape[1]))
        assert args[-1]["voxel_coords"].shape[0] == %(batch)d
        return step(*args)
      return fn

    def finish(key, res):
      params = jax.device_get(res.state.params)
      leaves = jax.tree_util.tree_leaves_with_path(params)
      np.savez(os.path.join(out, f"{key}_p{pid}.npz"), **{jax.tree_util.keystr(k): np.asarray(v) for k, v in leaves})
      report[key] = {"resumed_from": res.resumed_from, "steps_run": res.steps_run,
                     "loss": float(res.last_metrics["loss"])}

    # Plain training.
    fns = standin_fns(8)
    sampler = loop.StepSampler(ds, batch_size=%(batch)d, seed=5)
    def make_state():
      return loop.create_state(cfg.train, fns.init(jax.random.PRNGKey(0), ex), steps, jax.random.PRNGKey(1))
    step = sharding.jit_data_parallel(make_step(fns, loop.lr_schedule(cfg.train, steps)), mesh)
    res = loop.run_loop(workdir=os.path.join(workdir, "train"), train_config=cfg.train, state=None,
                        make_state=make_state, step_fn=traced(step, "train"), sampler=sampler,
                        total_steps=steps, mesh=mesh, desc="train", progress=False)
    report["train_loads"] = list(ds.loads)
    finish("train", res)

    # Distillation (the paper's KD step) from a stand-in teacher.
    from mambakd_jax.distill import projectors
    from mambakd_jax.distill.step import DistillSpec, paper_method
    from mambakd_jax.train.step import init_kd_params
    ds.loads = []
    spec = DistillSpec(box_aware=True, voxel_size=VOXEL, point_cloud_range=PCR, head_stride=1.0)
    teacher, student = standin_fns(16), standin_fns(8)
    t_vars = teacher.init(jax.random.PRNGKey(7), ex)
    method = paper_method(projectors.make_projector("conv1x1", 16, cfg.model), spec)
    def make_kd_state():
      s_vars = student.init(jax.random.PRNGKey(2), ex)
      p = init_kd_params(method, student, s_vars, teacher, t_vars, ex, jax.random.PRNGKey(3))
      return loop.create_state(cfg.train, s_vars, steps, jax.random.PRNGKey(4), {"projector": p})
    kd = sharding.jit_data_parallel(make_step(student, loop.lr_schedule(cfg.train, steps), method, teacher),
                                    mesh, num_replicated_args=2)
    sampler = loop.StepSampler(ds, batch_size=%(batch)d, seed=6)
    cfg.train.ckpt_every_steps = 100   # epoch ends only
    res = loop.run_loop(workdir=os.path.join(workdir, "distill"), train_config=cfg.train, state=None,
                        make_state=make_kd_state, step_fn=traced(kd, "distill"), sampler=sampler,
                        total_steps=steps, mesh=mesh, step_args=(t_vars,), desc="distill", progress=False)
    report["distill_loads"] = list(ds.loads)
    finish("distill", res)
    with open(os.path.join(out, f"report_p{pid}.json"), "w") as f:
      json.dump(report, f)
""") % {"n": N_SAMPLES, "batch": BATCH}


def _env(cache=None):
  env = dict(os.environ)
  env["JAX_PLATFORMS"] = "cpu"
  env["MAMBAKD_NO_PROGRESS"] = "1"
  # One CPU device per process; LLVM -O0 roughly halves the compile time of the steps.
  env["XLA_FLAGS"] = "--xla_force_host_platform_device_count=1 --xla_backend_optimization_level=0"
  env["MAMBAKD_XLA_CACHE"] = str(cache) if cache else ""
  env["PYTHONPATH"] = os.pathsep.join([ROOT, TESTS, env.get("PYTHONPATH", "")])
  return env


def _launch_cmd(tmp_path, name, processes, workdir, die, timeout):
  out = tmp_path / name
  out.mkdir()
  script = tmp_path / "worker.py"
  script.write_text(WORKER)
  cmd = [sys.executable, "-m", "mambakd_jax.launch", "--processes", str(processes), "--timeout",
         str(timeout - 20), "--grace", "5", "--script", str(script), "--", str(out), str(workdir),
         str(STEPS), die]
  return cmd, out


def _launch(tmp_path, name, processes, workdir, die="", timeout=420):
  cmd, out = _launch_cmd(tmp_path, name, processes, workdir, die, timeout)
  r = subprocess.run(cmd, cwd=ROOT, env=_env(tmp_path / "xla"), capture_output=True, text=True,
                     timeout=timeout)
  return r, out


class _Background:
  """The 1-process reference job, started at once and waited for when a test needs it (it runs
  beside the multi-process jobs: the compiles are mostly single-threaded)."""

  def __init__(self, tmp, timeout=480):
    cmd, self.out = _launch_cmd(tmp, "one", 1, tmp / "wd", "", timeout)
    self.timeout = timeout
    self.proc = subprocess.Popen(cmd, cwd=ROOT, env=_env(tmp / "xla"), stdout=subprocess.PIPE,
                                 stderr=subprocess.PIPE, text=True)
    self.checked = False

  def result(self):
    if not self.checked:
      try:
        _, err = self.proc.communicate(timeout=self.timeout)
      except subprocess.TimeoutExpired:
        self.proc.kill()
        self.proc.communicate()
        raise
      assert self.proc.returncode == 0, err[-4000:]
      self.checked = True
    return self.out

  def close(self):
    if self.proc.poll() is None:
      self.proc.kill()
      self.proc.communicate()


def _report(out, pid):
  with open(out / f"report_p{pid}.json") as f:
    return json.load(f)


def _params(out, key, pid):
  return dict(np.load(out / f"{key}_p{pid}.npz"))


def _epoch_counts(workdir, step):
  with open(workdir / "metrics.jsonl") as f:
    recs = [json.loads(l) for l in f]
  return [r.get("data/voxel_capacity_drops", 0) for r in recs if r["split"] == "epoch" and r["step"] == step][-1]


def _expected_shares(seed, processes):
  """Per process: the sample indices it must load over the run (StepSampler's order, its rows)."""
  from mambakd_jax.train.loop import StepSampler

  class Len:
    def __len__(self):
      return N_SAMPLES
  s = StepSampler(Len(), BATCH, seed=seed)
  per = BATCH // processes
  return [[int(i) for st in range(STEPS) for i in s.indices(st)[1][p * per:(p + 1) * per]]
          for p in range(processes)], [s.indices(st)[1] for st in range(STEPS)]


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
  bg = _Background(tmp_path_factory.mktemp("mp_ref"))
  yield bg
  bg.close()


@pytest.mark.slow
def test_two_processes_killed_and_restarted_match_one_process(tmp_path, reference):
  wd = tmp_path / "wd"
  # Process 1 kills itself (SIGKILL) while loading its share of step 3: the launcher stops process 0.
  r, _ = _launch(tmp_path, "killed", 2, wd, die="1:7")
  assert r.returncode == 128 + signal.SIGKILL, (r.returncode, r.stderr[-4000:])
  ckpts = sorted(int(d) for d in os.listdir(wd / "train" / "checkpoints") if d.isdigit())
  assert ckpts and max(ckpts) < STEPS, ckpts
  # Restart both: they resume from the same (newest) checkpoint and finish.
  r, out = _launch(tmp_path, "resumed", 2, wd)
  assert r.returncode == 0, r.stderr[-4000:]
  reps = [_report(out, p) for p in range(2)]
  reference = reference.result()
  ref = _report(reference, 0)
  assert [rp["processes"] for rp in reps] == [2, 2] and ref["processes"] == 1
  assert reps[0]["train"]["resumed_from"] == reps[1]["train"]["resumed_from"]
  start = reps[0]["train"]["resumed_from"]
  assert start is not None and start in ckpts and start >= 1, (start, ckpts)
  assert reps[0]["train"]["steps_run"] == STEPS - start
  # Each process loaded exactly its rows of the remaining global batches, nothing else.
  for key, seed in (("train", 5), ("distill", 6)):
    shares, batches = _expected_shares(seed, 2)
    first = start if key == "train" else 0
    per = (BATCH // 2)
    for p in range(2):
      assert reps[p][f"{key}_loads"] == shares[p][first * per:], (key, p)
    # Agreed rungs: the global batch has the one-process batch's shape at every step.
    assert reps[0][f"{key}_shapes"] == reps[1][f"{key}_shapes"] == ref[f"{key}_shapes"][first:], key
  # The shares needed different rungs in some step (so the agreement was exercised).
  sizes = [20 if i % 4 == 0 else 14 for i in range(N_SAMPLES)]
  _, batches = _expected_shares(5, 2)
  assert any((max(sizes[i] for i in b[:2]) > 16) != (max(sizes[i] for i in b[2:]) > 16) for b in batches)
  assert {32, 48} <= set(ref["train_shapes"]), ref["train_shapes"]   # batches were cut to both rungs
  # The epoch's truncation count is the job's total (both processes' shares), as in one process.
  drops = [_epoch_counts(d / "train", 6) for d in (reference / ".." / "wd", wd)]
  assert drops[0] == drops[1] == sum(sizes[i] > 16 for b in batches[3:] for i in b), drops
  # Final parameters: both processes hold the one-process parameters.
  for key in ("train", "distill"):
    want = _params(reference, key, 0)
    for p in range(2):
      got = _params(out, key, p)
      assert got.keys() == want.keys()
      for k in want:
        np.testing.assert_allclose(got[k], want[k], rtol=2e-5, atol=2e-6, err_msg=f"{key} p{p} {k}")
    np.testing.assert_allclose(reps[0][key]["loss"], ref[key]["loss"], rtol=1e-4)
  # The 2-process checkpoints restore in a one-process reader.
  from mambakd_jax.train.checkpoint import restore_variables
  step, variables = restore_variables(str(wd / "train"))
  assert step == STEPS
  import jax
  flat = {jax.tree_util.keystr(k): np.asarray(v) for k, v in jax.tree_util.tree_leaves_with_path(variables["params"])}
  want = _params(reference, "train", 0)
  assert set(flat) == set(want)
  for k in want:
    np.testing.assert_allclose(flat[k], want[k], rtol=2e-5, atol=2e-6, err_msg=k)


@pytest.mark.slow
@pytest.mark.skipif(os.environ.get("MAMBAKD_TEST_4PROC", "") in ("", "0"),
                    reason="4 processes on 2 cores take minutes: set MAMBAKD_TEST_4PROC=1")
def test_four_processes_match_one_process(tmp_path, reference):
  r, out = _launch(tmp_path, "four", 4, tmp_path / "wd", timeout=570)
  assert r.returncode == 0, r.stderr[-4000:]
  reference = reference.result()
  ref = _report(reference, 0)
  for p in range(4):
    rp = _report(out, p)
    assert rp["processes"] == 4
    for key, seed in (("train", 5), ("distill", 6)):
      assert rp[f"{key}_loads"] == _expected_shares(seed, 4)[0][p], (key, p)
      assert rp[f"{key}_shapes"] == ref[f"{key}_shapes"], key
      want, got = _params(reference, key, 0), _params(out, key, p)
      for k in want:
        np.testing.assert_allclose(got[k], want[k], rtol=2e-5, atol=2e-6, err_msg=f"{key} p{p} {k}")


@pytest.mark.slow
@pytest.mark.skipif(os.environ.get("MAMBAKD_TEST_MP_CLI", "") in ("", "0"),
                    reason="the tiny detector in 2 processes takes ~10 min on 2 loaded cores: set MAMBAKD_TEST_MP_CLI=1")
@pytest.mark.parametrize("mode", ["train", "distill"])
def test_cli_two_processes_match_one_process(tmp_path, mode):
  """`python -m mambakd_jax.launch --processes 2 -- --mode <mode>` with the tiny detector (global batch
  2: one sample per process) reproduces the 1-process CLI run: the same loss at every step.

  Parameters match except where Adam amplifies rounding noise: a bias feeding a BatchNorm has a zero
  true gradient, its float gradient is noise that differs with the reduction order (one device vs an
  all-reduce), and Adam moves it by about +-lr per step whatever the noise's size (measured: 37 of 368
  arrays, all at most 0.0065 apart, the largest three biases before a BatchNorm). So most arrays must
  match closely and none may differ by more than 2 * lr per step.
  """
  from mambakd_jax.train.checkpoint import restore_variables
  import jax
  env = _env(tmp_path / "xla")
  losses, params = [], []
  for n in (1, 2):
    wd = tmp_path / f"wd{n}"
    cmd = [sys.executable, "-m", "mambakd_jax.launch", "--processes", str(n), "--timeout", "1700", "--",
           "--config", "configs/student_h.py:tiny", "--mode", mode, "--config.train.steps=2",
           "--config.train.log_every_steps=1", "--workdir", str(wd)]
    r = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=1800)
    assert r.returncode == 0, r.stderr[-4000:]
    stage = wd / ("train" if mode == "train" else "student_kd")
    with open(stage / "metrics.jsonl") as f:
      recs = [json.loads(l) for l in f]
    losses.append([rec["loss"] for rec in recs if rec["split"] == mode and "loss" in rec])
    _, v = restore_variables(str(stage))
    params.append({jax.tree_util.keystr(k): np.asarray(x) for k, x in jax.tree_util.tree_leaves_with_path(v)})
  assert len(losses[0]) == 2
  np.testing.assert_allclose(losses[1], losses[0], rtol=1e-4)
  assert params[0].keys() == params[1].keys()
  close = [np.allclose(params[1][k], params[0][k], rtol=1e-4, atol=1e-5) for k in params[0]]
  assert np.mean(close) > 0.8, np.mean(close)
  worst = max(float(np.max(np.abs(params[1][k] - params[0][k]))) for k in params[0])
  assert worst <= 2 * 2 * 0.003 + 1e-4, worst   # 2 steps, tiny lr 0.003


def test_launcher_stops_the_job_when_one_process_fails(tmp_path):
  """A process that exits with an error ends the job with its status; the others are stopped."""
  script = tmp_path / "fail.py"
  script.write_text(textwrap.dedent("""
      import os, sys, time
      if os.environ["JAX_PROCESS_ID"] == "1":
        sys.exit(3)
      time.sleep(120)
  """))
  cmd = [sys.executable, "-m", "mambakd_jax.launch", "--processes", "2", "--grace", "2", "--script",
         str(script)]
  r = subprocess.run(cmd, cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=60)
  assert r.returncode == 3, r.stderr


def test_launcher_timeout_and_env(tmp_path):
  script = tmp_path / "env.py"
  script.write_text(textwrap.dedent("""
      import os, time
      keys = ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID", "JAX_CPU_COLLECTIVES_IMPLEMENTATION")
      print(" ".join(os.environ[k] for k in keys), flush=True)
      time.sleep(120)
  """))
  cmd = [sys.executable, "-m", "mambakd_jax.launch", "--processes", "2", "--timeout", "3", "--grace", "2",
         "--log_dir", str(tmp_path / "logs"), "--script", str(script)]
  r = subprocess.run(cmd, cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=60)
  assert r.returncode == 124, r.stderr
  addr, n, pid, coll = r.stdout.split()
  assert addr.startswith("127.0.0.1:") and n == "2" and pid == "0" and coll == "gloo"
  assert (tmp_path / "logs" / "process_1.log").read_text().split()[2] == "1"


# ------------------------------------------------------------------------------ shared synthetic dataroot

ENSURE = textwrap.dedent("""
    import json, sys
    from mambakd_jax.config import make_config
    from mambakd_jax.data import pipeline
    cfg = make_config("tiny").data
    root, version = pipeline.ensure_synthetic_root(cfg, sys.argv[1], progress=False)
    print(json.dumps({"root": root, "version": version}))
""")


def test_processes_sharing_a_workdir_generate_the_dataroot_once(tmp_path):
  """Three processes start on an empty workdir at once: one generates, the others wait; all of them
  get the same complete dataroot, and nothing is left behind (temporary copies, the lock)."""
  script = tmp_path / "ensure.py"
  script.write_text(ENSURE)
  wd = tmp_path / "wd"
  env = _env()
  procs = [subprocess.Popen([sys.executable, str(script), str(wd)], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True) for _ in range(3)]
  outs = []
  for p in procs:
    try:
      out, err = p.communicate(timeout=180)
    except subprocess.TimeoutExpired:
      for q in procs:
        q.kill()
      raise
    assert p.returncode == 0, err[-3000:]
    outs.append(json.loads(out.strip().splitlines()[-1]))
  assert len({o["root"] for o in outs}) == 1
  root = outs[0]["root"]
  assert sorted(os.listdir(wd)) == ["data"], os.listdir(wd)
  from mambakd_jax.data import nuscenes as nu
  assert nu.load_infos(root, outs[0]["version"], "train", 1, False)


def test_dataroot_lock_of_a_dead_process_is_taken_over(tmp_path):
  from mambakd_jax.config import make_config
  from mambakd_jax.data import pipeline
  cfg = make_config("tiny").data
  wd = tmp_path / "wd"
  wd.mkdir()
  dead = subprocess.Popen([sys.executable, "-c", "pass"])
  dead.wait()
  import socket
  (wd / "data.lock").write_text(f"{socket.gethostname()} {dead.pid}\n")
  root, _ = pipeline.ensure_synthetic_root(cfg, str(wd), progress=False)
  assert os.path.isfile(os.path.join(root, "synthetic_meta.json"))
  assert sorted(os.listdir(wd)) == ["data"]


def test_dataroot_lock_held_by_a_live_process_times_out(tmp_path, monkeypatch):
  from mambakd_jax.config import make_config
  from mambakd_jax.data import pipeline
  cfg = make_config("tiny").data
  wd = tmp_path / "wd"
  wd.mkdir()
  import socket
  (wd / "data.lock").write_text(f"{socket.gethostname()} {os.getpid()}\n")
  monkeypatch.setenv(pipeline.LOCK_TIMEOUT_ENV, "0.5")
  with pytest.raises(TimeoutError, match="delete the lock"):
    pipeline.ensure_synthetic_root(cfg, str(wd), progress=False)


def test_launcher_forwards_sigterm(tmp_path):
  """SIGTERM to the launcher reaches every process (each records it and exits 0); the launcher
  then exits with 128 + SIGTERM."""
  script = tmp_path / "trap.py"
  script.write_text(textwrap.dedent(f"""
      import os, signal, sys, time
      pid = os.environ["JAX_PROCESS_ID"]
      def on_term(*_):
        open(os.path.join({str(tmp_path)!r}, "term_" + pid), "w").close()
        sys.exit(0)
      signal.signal(signal.SIGTERM, on_term)
      open(os.path.join({str(tmp_path)!r}, "ready_" + pid), "w").close()
      time.sleep(120)
  """))
  import time
  cmd = [sys.executable, "-m", "mambakd_jax.launch", "--processes", "2", "--grace", "5", "--timeout", "100",
         "--script", str(script)]
  p = subprocess.Popen(cmd, cwd=ROOT, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE)
  try:
    deadline = time.monotonic() + 60
    while not all((tmp_path / f"ready_{i}").exists() for i in range(2)):
      assert time.monotonic() < deadline and p.poll() is None
      time.sleep(0.1)
    p.send_signal(signal.SIGTERM)
    rc = p.wait(timeout=60)
  finally:
    if p.poll() is None:
      p.kill()
  assert rc == 128 + signal.SIGTERM
  assert (tmp_path / "term_0").exists() and (tmp_path / "term_1").exists()
