"""A real training subprocess killed with SIGKILL mid-run and resumed ends with the uninterrupted params."""

import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TOTAL = 20

WORKER = textwrap.dedent(f"""
    import sys, time
    import jax, numpy as np
    from test_distill_step import StandInDataset, make_batch, standin_fns
    from mambakd_jax.config import make_config
    from mambakd_jax.train import loop
    from mambakd_jax.train.step import make_step
    workdir, out = sys.argv[1], sys.argv[2]
    cfg = make_config("tiny")
    cfg.train.ckpt_every_steps = 1
    cfg.train.keep_checkpoints = 3
    cfg.train.log_every_steps = 1
    cfg.train.eval_every_epochs = 1
    fns = standin_fns(8)
    sampler = loop.StepSampler(StandInDataset(8), batch_size=2, seed=3)
    variables = jax.jit(fns.init)(jax.random.PRNGKey(0), make_batch(0, b=2))
    state = loop.create_state(cfg.train, variables, {TOTAL}, jax.random.PRNGKey(1))
    jstep = jax.jit(make_step(fns))
    def slow_step(s, b):
      time.sleep(0.15)     # leaves time to kill the process mid-run
      return jstep(s, b)
    evals = []
    def eval_fn(s):
      evals.append(1)
      return {{"mAP": float(len(evals)) / 10, "NDS": 0.0}}
    res = loop.run_loop(workdir=workdir, train_config=cfg.train, state=state, step_fn=slow_step,
                        sampler=sampler, total_steps={TOTAL}, eval_fn=eval_fn, progress=False)
    leaves = jax.tree_util.tree_leaves_with_path({{"p": res.state.params, "o": res.state.opt_state,
                                                  "bs": res.state.batch_stats, "rng": res.state.rng}})
    np.savez(out, step=np.asarray(res.state.step), resumed=np.asarray(-1 if res.resumed_from is None else res.resumed_from),
             **{{jax.tree_util.keystr(k): np.asarray(v) for k, v in leaves}})
""")


def _env():
  env = dict(os.environ)
  env["JAX_PLATFORMS"] = "cpu"
  env["MAMBAKD_NO_PROGRESS"] = "1"
  env["PYTHONPATH"] = os.pathsep.join([ROOT, os.path.join(ROOT, "tests"), env.get("PYTHONPATH", "")])
  return env


def _steps(ckdir):
  if not os.path.isdir(ckdir):
    return []
  return sorted(int(d) for d in os.listdir(ckdir) if d.isdigit())


def test_sigkill_and_resume_matches_uninterrupted(tmp_path):
  script = tmp_path / "worker.py"
  script.write_text(WORKER)
  env = _env()
  # Interrupted run: start, wait for a few checkpoints, SIGKILL, then resume to the end.
  wd_b = tmp_path / "b"
  proc = subprocess.Popen([sys.executable, str(script), str(wd_b), str(tmp_path / "b.npz")], env=env,
                          stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
  deadline = time.time() + 150
  while time.time() < deadline and proc.poll() is None and (not _steps(wd_b / "checkpoints")
                                                            or max(_steps(wd_b / "checkpoints")) < 6):
    time.sleep(0.05)
  assert proc.poll() is None, "worker finished or died before it could be killed: " + proc.stderr.read().decode()[-2000:]
  os.kill(proc.pid, signal.SIGKILL)
  proc.wait()
  proc.stderr.close()
  killed_at = max(_steps(wd_b / "checkpoints"))
  assert 6 <= killed_at < TOTAL
  r = subprocess.run([sys.executable, str(script), str(wd_b), str(tmp_path / "b.npz")], env=env,
                     capture_output=True, text=True, timeout=200)
  assert r.returncode == 0, r.stderr[-3000:]
  # Uninterrupted run.
  r = subprocess.run([sys.executable, str(script), str(tmp_path / "a"), str(tmp_path / "a.npz")], env=env,
                     capture_output=True, text=True, timeout=200)
  assert r.returncode == 0, r.stderr[-3000:]
  a, b = dict(np.load(tmp_path / "a.npz")), dict(np.load(tmp_path / "b.npz"))
  assert int(a["resumed"]) == -1 and int(b["resumed"]) >= killed_at - 1
  assert int(a["step"]) == int(b["step"]) == TOTAL
  assert a.keys() == b.keys()
  for k in a:
    if k in ("resumed",):
      continue
    np.testing.assert_allclose(b[k], a[k], rtol=1e-6, atol=1e-7, err_msg=k)
  # Logs, TensorBoard events and the validation curve exist.
  assert (wd_b / "metrics.jsonl").exists() and (wd_b / "val_curve.png").exists()
  assert any(f.startswith("events.out.tfevents") for f in os.listdir(wd_b / "tb"))


def test_nonfinite_steps_stop_with_clear_error(tmp_path):
  import jax
  import jax.numpy as jnp
  from test_distill_step import StandInDataset, make_batch, standin_fns
  from mambakd_jax.config import make_config
  from mambakd_jax.train import loop
  from mambakd_jax.train.step import make_step
  cfg = make_config("tiny")
  cfg.train.max_nonfinite_in_row = 3
  base = standin_fns(8)
  fns = loop.ModelFns(init=base.init, apply=base.apply,
                      loss=lambda out, b: (base.loss(out, b)[0] * jnp.nan, {}))
  sampler = loop.StepSampler(StandInDataset(4), batch_size=2)
  variables = jax.jit(fns.init)(jax.random.PRNGKey(0), make_batch(0, b=2))
  state = loop.create_state(cfg.train, variables, 10, jax.random.PRNGKey(1))
  with pytest.raises(FloatingPointError, match="3 steps in a row"):
    loop.run_loop(workdir=str(tmp_path), train_config=cfg.train, state=state,
                  step_fn=jax.jit(make_step(fns)), sampler=sampler, total_steps=10, progress=False)
