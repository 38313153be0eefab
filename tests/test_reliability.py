"""Nothing lost, nothing silent: damaged checkpoints heal, changed runs are refused, bad inputs fail fast.

The checkpoint cases inject faults into real checkpoints written by a real (stand-in model) training
loop: one uninterrupted run is shared by the module, each test damages a copy of its workdir.
"""

import json
import os
import shutil
import socket
import subprocess
import sys
import textwrap
import warnings

import jax
import numpy as np
import pytest

from mambakd_jax.train import checkpoint as ckpt_lib
from mambakd_jax.train import loop
from mambakd_jax.train.step import make_step

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TOTAL = 6

# orbax's failed restores leave asyncio 'Event loop is closed' noise behind (harmless).
pytestmark = pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")


def _env():
  env = dict(os.environ)
  env["JAX_PLATFORMS"] = "cpu"
  env["MAMBAKD_NO_PROGRESS"] = "1"
  env["PYTHONPATH"] = os.pathsep.join([ROOT, os.path.join(ROOT, "tests"), env.get("PYTHONPATH", "")])
  return env


# ------------------------------------------------------------------------------------------ training

_FNS = {}


def _fns():
  if not _FNS:
    from test_distill_step import make_batch, standin_fns
    fns = standin_fns(8)
    _FNS["fns"] = fns
    _FNS["step"] = jax.jit(make_step(fns))
    _FNS["vars"] = jax.jit(fns.init)(jax.random.PRNGKey(0), make_batch(0, b=2))
  return _FNS


class _Dataset:
  """The stand-in dataset with the `stats` counters of data/pipeline.py (optionally incremented)."""

  def __init__(self, truncate_boxes: bool = False):
    import collections
    from test_distill_step import StandInDataset
    self.inner = StandInDataset(8)
    self.stats = collections.Counter()
    self.M = 3
    self.truncate_boxes = truncate_boxes

  def __len__(self):
    return len(self.inner)

  def get_batch(self, indices, epoch, rng):
    if self.truncate_boxes:
      self.stats["boxes_truncated"] += 1
    return self.inner.get_batch(indices, epoch, rng)


def _config(lr=0.003):
  from mambakd_jax.config import make_config
  cfg = make_config("tiny")
  cfg.train.ckpt_every_steps = 1
  cfg.train.keep_checkpoints = 3
  cfg.train.log_every_steps = 1
  cfg.train.lr = lr
  return cfg


def _train(workdir, total=TOTAL, lr=0.003, dataset=None, **kw):
  f = _fns()
  cfg = _config(lr)
  os.makedirs(workdir, exist_ok=True)
  with open(os.path.join(workdir, "config.json"), "w") as fh:   # as the pipeline stages write it
    fh.write(cfg.to_json_best_effort())
  sampler = loop.StepSampler(dataset or _Dataset(), batch_size=2, seed=3)
  state = loop.create_state(cfg.train, f["vars"], total, jax.random.PRNGKey(1))
  return loop.run_loop(workdir=str(workdir), train_config=cfg.train, state=state, step_fn=f["step"],
                       sampler=sampler, total_steps=total, progress=False, **kw)


def _steps(workdir):
  return sorted(int(d) for d in os.listdir(os.path.join(workdir, "checkpoints")) if d.isdigit())


def _params(res):
  return {k: np.asarray(v) for k, v in ckpt_lib.flat_leaves(res.state.params).items()}


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
  wd = tmp_path_factory.mktemp("trained") / "wd"
  res = _train(wd)
  assert _steps(wd) == [4, 5, 6] and res.steps_run == TOTAL
  return wd, _params(res)


@pytest.fixture
def run_copy(trained, tmp_path):
  src, final = trained
  wd = tmp_path / "wd"
  shutil.copytree(src, wd)
  return wd, final


def _files(d):
  return sorted(os.path.join(r, f) for r, _, fs in os.walk(d) for f in fs)


def _largest_data_file(step_dir):
  return max((p for p in _files(os.path.join(step_dir, "state")) if os.sep + "d" + os.sep in p),
             key=os.path.getsize)


def _assert_healed(wd, final, res, damaged_step=TOTAL):
  """The damaged step is kept aside untouched, retrained, saved again, and the result is unchanged."""
  assert res.resumed_from == damaged_step - 1 and res.steps_run == 1
  assert os.path.isdir(os.path.join(wd, "checkpoints", f"{damaged_step}.corrupt"))
  assert damaged_step in _steps(wd)
  got = _params(res)
  for k in final:
    np.testing.assert_array_equal(got[k], final[k], err_msg=k)
  # The healed step restores without a warning.
  with warnings.catch_warnings():
    warnings.simplefilter("error", RuntimeWarning)
    with ckpt_lib.Checkpointer(os.path.join(wd, "checkpoints")) as ck:
      assert ck.restore(None)[0] == damaged_step


# ------------------------------------------------------------------------------------------ checkpoints

def test_truncated_newest_is_moved_aside_and_rewritten(run_copy):
  wd, final = run_copy
  for p in _files(os.path.join(wd, "checkpoints", "6", "state", "ocdbt.process_0", "d")):
    with open(p, "r+b") as fh:
      fh.truncate(os.path.getsize(p) // 2)
  kept = {os.path.relpath(p, os.path.join(wd, "checkpoints", "6")): os.path.getsize(p)
          for p in _files(os.path.join(wd, "checkpoints", "6"))}
  with pytest.warns(RuntimeWarning, match=r"step 6 .* moved to 6\.corrupt, falling back"):
    res = _train(wd)
  _assert_healed(wd, final, res)
  aside = os.path.join(wd, "checkpoints", "6.corrupt")
  assert {os.path.relpath(p, aside): os.path.getsize(p) for p in _files(aside)} == kept


def test_flipped_bytes_fail_the_checksum(run_copy):
  wd, final = run_copy
  p = _largest_data_file(os.path.join(wd, "checkpoints", "6"))
  size = os.path.getsize(p)
  with open(p, "r+b") as fh:
    fh.seek(size // 3)
    fh.write(np.random.default_rng(0).integers(0, 256, min(4096, size // 2), np.uint8).tobytes())
  with pytest.warns(RuntimeWarning, match="step 6 .*(checksum|non-finite|failed)"):
    res = _train(wd)
  _assert_healed(wd, final, res)


def test_arrays_that_decode_but_differ_fail_the_checksum(run_copy):
  """Step 6's arrays replaced by step 5's (well-formed files, wrong content): the checksum catches it."""
  wd, final = run_copy
  ck = os.path.join(wd, "checkpoints")
  shutil.rmtree(os.path.join(ck, "6", "state"))
  shutil.copytree(os.path.join(ck, "5", "state"), os.path.join(ck, "6", "state"))
  with pytest.warns(RuntimeWarning, match=r"step 6 .*checksum mismatch.*moved to 6\.corrupt"):
    res = _train(wd)
  _assert_healed(wd, final, res)


def test_checksum_mismatch_and_nonfinite_are_treated_as_damage(tmp_path, monkeypatch):
  """Values that decode fine but differ from what was saved (or are non-finite) are not restored."""
  import jax.numpy as jnp
  d = str(tmp_path / "ck")
  good = {"w": jnp.arange(4.0)}
  with ckpt_lib.Checkpointer(d, async_save=False) as ck:
    ck.save(1, good)
    digest = ckpt_lib.state_digest
    with monkeypatch.context() as m:   # step 2 records the checksum of other values
      m.setattr(ckpt_lib, "state_digest", lambda t: digest({"w": jnp.zeros(4)}))
      ck.save(2, good)
    ck.save(3, {"w": jnp.asarray([0.0, jnp.nan, 1.0, 2.0])})
  with ckpt_lib.Checkpointer(d) as ck:
    with pytest.warns(RuntimeWarning) as rec:
      step, state, _ = ck.restore(None)
    assert step == 1
    np.testing.assert_array_equal(np.asarray(state["w"]), np.arange(4.0))
    msgs = " ".join(str(w.message) for w in rec)
    assert "non-finite values in w" in msgs and "checksum mismatch" in msgs
    assert ck.all_steps() == [1]
  assert sorted(os.listdir(d)) == ["1", "2.corrupt", "3.corrupt"]


def test_deleted_metadata_is_moved_aside_and_rewritten(run_copy):
  wd, final = run_copy
  shutil.rmtree(os.path.join(wd, "checkpoints", "6", "meta"))
  with pytest.warns(RuntimeWarning, match="step 6 .*moved to 6.corrupt"):
    res = _train(wd)
  _assert_healed(wd, final, res)


@pytest.mark.parametrize("change,expect", [
    (dict(total=8), r"total_steps 6 -> 8"),
    (dict(total=4), r"total_steps 6 -> 4"),
    (dict(lr=0.001), r"train\.lr 0\.003 -> 0\.001"),
])
def test_resume_with_a_changed_run_is_refused(run_copy, change, expect):
  wd, _ = run_copy
  before = _files(os.path.join(wd, "checkpoints"))
  with pytest.raises(loop.RunChangedError, match=expect + r".*--allow_changed_run"):
    _train(wd, **change)
  assert _files(os.path.join(wd, "checkpoints")) == before      # nothing moved, nothing written


def test_run_changes_ignores_keys_of_another_code_version():
  old = loop.run_signature({"train": {"lr": 0.1}, "data": {"voxel_size": [0.4, 0.4, 0.5]}})
  new = loop.run_signature({"train": {"lr": 0.1, "new_key": 1}, "data": {"voxel_size": [0.2, 0.2, 0.5]}})
  assert loop.run_changes({"total_steps": 6, "run": old}, 6, new) == ["data.voxel_size [0.4, 0.4, 0.5] -> "
                                                                      "[0.2, 0.2, 0.5]"]
  assert loop.run_changes({"total_steps": 6}, 6, new) == []          # a checkpoint without a signature


def test_resume_with_a_changed_run_continues_when_asked(run_copy, monkeypatch):
  wd, _ = run_copy
  monkeypatch.setenv(loop.ALLOW_CHANGED_RUN_ENV, "1")
  with pytest.warns(RuntimeWarning, match="total_steps 6 -> 8.*continuing"):
    res = _train(wd, total=8)
  assert res.resumed_from == 6 and res.steps_run == 2 and _steps(wd)[-1] == 8


def test_truncations_are_reported_per_epoch(tmp_path):
  wd = tmp_path / "wd"
  with pytest.warns(RuntimeWarning, match=r"epoch 1: 4 samples had more GT boxes than max_boxes=3"):
    _train(wd, total=4, dataset=_Dataset(truncate_boxes=True))
  recs = [json.loads(l) for l in open(wd / "metrics.jsonl")]
  epochs = [r for r in recs if r["split"] == "epoch"]
  assert [r["data/boxes_truncated"] for r in epochs] == [4.0]


def _tiny(name):
  from mambakd_jax import pipeline
  return pipeline.load_config_file(os.path.join(ROOT, "configs", f"{name}.py"), "tiny")


def test_checkpoint_of_another_model_names_both(tmp_path):
  """predict / eval / export with student_a on a student_h workdir: one clear error, no restore."""
  import jax.numpy as jnp
  from mambakd_jax import main
  from mambakd_jax.bench.complexity import frame_batch
  h, a = _tiny("student_h"), _tiny("student_a")
  fns = loop.detector_fns(h)
  shapes = jax.eval_shape(fns.init, jax.random.PRNGKey(0), frame_batch(h, None))
  d = tmp_path / "wd" / "train"
  os.makedirs(d)
  (d / "config.json").write_text(h.to_json_best_effort())
  with ckpt_lib.Checkpointer(str(d / "checkpoints"), async_save=False) as ck:
    ck.save(4, jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), dict(shapes)))
  with pytest.raises(ckpt_lib.CheckpointMismatchError,
                     match=r"holds a checkpoint of 'student_h', not of 'student_a' .*: \d+ arrays differ"):
    main._load_variables(a, str(tmp_path / "wd"), allow_fresh=False)
  assert sorted(os.listdir(d / "checkpoints")) == ["4"]             # not treated as damage
  _, where, step = main._load_variables(h, str(tmp_path / "wd"), allow_fresh=False)
  assert where == str(d) and step == 4


MP_WRITER = textwrap.dedent("""
    import sys
    pid, port, out = int(sys.argv[1]), sys.argv[2], sys.argv[3]
    import jax
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator_address=f"127.0.0.1:{port}", num_processes=2, process_id=pid)
    import numpy as np
    from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
    from mambakd_jax.train.checkpoint import Checkpointer
    mesh = Mesh(np.array(jax.devices()), ("data",))
    full = np.arange(32, dtype=np.float32).reshape(8, 4)
    w = jax.make_array_from_callback((8, 4), NamedSharding(mesh, P("data")), lambda i: full[i])
    b = jax.make_array_from_callback((4,), NamedSharding(mesh, P()), lambda i: np.ones(4, np.float32)[i])
    with Checkpointer(out, async_save=False) as ck:
      ck.save(3, {"params": {"w": w}, "batch_stats": {"b": b}}, {"x": 1})
""")


def test_two_process_checkpoint_restores_in_one_process(tmp_path):
  """A checkpoint written by 2 processes (sharded params) is read by a 1-process tool."""
  script = tmp_path / "writer.py"
  script.write_text(MP_WRITER)
  with socket.socket() as s:
    s.bind(("127.0.0.1", 0))
    port = str(s.getsockname()[1])
  out = str(tmp_path / "wd" / "checkpoints")
  procs = [subprocess.Popen([sys.executable, str(script), str(i), port, out], env=_env(),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE) for i in range(2)]
  try:
    errs = [p.communicate(timeout=120)[1].decode()[-2000:] for p in procs]
  finally:
    for p in procs:
      if p.poll() is None:
        p.kill()
  assert all(p.returncode == 0 for p in procs), errs
  step, v = ckpt_lib.restore_variables(str(tmp_path / "wd"))
  assert step == 3
  np.testing.assert_array_equal(np.asarray(v["params"]["w"]), np.arange(32, dtype=np.float32).reshape(8, 4))
  np.testing.assert_array_equal(np.asarray(v["batch_stats"]["b"]), np.ones(4))
  assert v["params"]["w"].sharding == jax.sharding.SingleDeviceSharding(jax.local_devices()[0])


# ------------------------------------------------------------------------------------------ inputs

def test_point_files_fail_with_one_clear_line(tmp_path):
  from mambakd_jax.data import io as pio
  (tmp_path / "empty.bin").write_bytes(b"")
  with pytest.raises(ValueError, match=r"empty\.bin holds no points"):
    pio.load_points(str(tmp_path / "empty.bin"), allow_empty=False)
  np.save(tmp_path / "empty.npy", np.zeros((0, 4), np.float32))
  with pytest.raises(ValueError, match="holds no points"):
    pio.load_points(str(tmp_path / "empty.npy"), allow_empty=False)
  os.makedirs(tmp_path / "dir.pcd.bin")
  with pytest.raises(ValueError, match=r"dir\.pcd\.bin is a directory"):
    pio.load_points(str(tmp_path / "dir.pcd.bin"))
  np.save(tmp_path / "s.npy", np.array([["a", "b", "c"]]))
  with pytest.raises(ValueError, match=r"s\.npy: expected a real \(float\) array"):
    pio.load_points(str(tmp_path / "s.npy"))
  np.save(tmp_path / "c.npy", np.ones((2, 3), np.complex64))
  with pytest.raises(ValueError, match=r"c\.npy: expected a real"):
    pio.load_points(str(tmp_path / "c.npy"))
  np.save(tmp_path / "i.npy", np.ones((2, 3), np.int16))
  with pytest.warns(RuntimeWarning, match=r"i\.npy: int16 points cast to float32"):
    assert pio.load_points(str(tmp_path / "i.npy")).dtype == np.float32


def test_predict_checks_inputs_before_the_model(tmp_path, monkeypatch):
  from mambakd_jax import main
  cfg = _tiny("student_h")

  def no_model(*a, **k):
    raise AssertionError("the model was loaded before the inputs were checked")
  monkeypatch.setattr(main, "_load_variables", no_model)
  (tmp_path / "empty.bin").write_bytes(b"")
  with pytest.raises(ValueError, match="holds no points"):
    main.mode_predict(cfg, str(tmp_path / "wd"), str(tmp_path / "empty.bin"))
  far = tmp_path / "far.npy"
  np.save(far, np.full((5, 5), 1e4, np.float32))
  (tmp_path / "file").write_text("x")
  with pytest.warns(UserWarning, match=r"far\.npy: none of its 5 points lies inside the point-cloud range"):
    with pytest.raises(OSError):   # the workdir cannot be created: fails before the model loads
      main.mode_predict(cfg, str(tmp_path / "file" / "wd"), str(far))
  with pytest.warns(UserWarning, match="point-cloud range"), pytest.raises(AssertionError, match="model"):
    main.mode_predict(cfg, str(tmp_path / "wd"), str(far))
  assert [n for n in os.listdir(tmp_path / "wd")] == []          # its temporary file removed


def test_numpy_voxelize_guards_its_int64_key():
  from mambakd_jax.data.voxelize import voxelize
  pts = np.zeros((3, 4), np.float32)
  with pytest.raises(ValueError, match="2\\*\\*24"):
    voxelize(pts, [-5e5, -5e5, -5e5, 5e5, 5e5, 5e5], [1e-3] * 3, 10)
  with pytest.raises(ValueError, match="overflows int64"):
    voxelize(pts, [-5e5, -5e5, -5e5, 5e5, 5e5, 5e5], [0.1] * 3, 10)


def test_cli_errors_are_one_line(tmp_path):
  def run(*args):
    r = subprocess.run([sys.executable, "-m", "mambakd_jax.main", *args], cwd=ROOT, env=_env(),
                       capture_output=True, text=True, timeout=120)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and lines[0].startswith("error: "), r.stderr[-2000:]
    return lines[0]
  line = run("--config", "configs/student_h.py:tiny", "--config.train.stepz=3", "--mode", "params")
  assert "--config.train.stepz" in line and 'Did you mean "steps"' in line
  assert "configs/nope.py not found" in run("--config", "configs/nope.py", "--mode", "params")
  line = run("--config", "configs/student_h.py:tiny", "--mode", "predict", "--workdir", str(tmp_path),
             "--points", str(tmp_path / "missing.bin"))
  assert "point file not found" in line


def test_list_valued_config_keys(monkeypatch):
  from mambakd_jax import main
  rest, lists = main._split_list_overrides(
      ["prog", "--config.data.voxel_size=[0.2, 0.2, 0.5]", "--config.train.mesh_axes=('data',)",
       "--config.train.steps=3"])
  assert rest == ["prog", "--config.train.steps=3"]
  cfg = _tiny("student_h")
  main._apply_list_overrides(cfg, lists)
  assert cfg.data.voxel_size == [0.2, 0.2, 0.5] and cfg.train.mesh_axes == ("data",)
  with pytest.raises(SystemExit):
    main._apply_list_overrides(cfg, [("data.voxel_sise", [1, 2, 3])])


# ------------------------------------------------------------------------------------------ eval CLI

@pytest.fixture(scope="module")
def synthetic_root(tmp_path_factory):
  from mambakd_jax.data import synthetic
  root = str(tmp_path_factory.mktemp("synthetic") / "data")
  synthetic.generate_from_config(_tiny("student_h").data, root, progress=False)
  return root


def test_eval_cli_rejects_bad_results(synthetic_root, tmp_path, capsys):
  from mambakd_jax.eval import nuscenes as cli
  from mambakd_jax.eval import nuscenes_metrics as nm
  version = next(n for n in os.listdir(synthetic_root) if n.startswith("v1.0"))
  tokens = nm.load_nuscenes_gt(synthetic_root, version, "val").sample_tokens
  meta = {"use_camera": False, "use_lidar": True, "use_radar": False, "use_map": False, "use_external": False}
  base = ["--dataroot", synthetic_root, "--version", version, "--split", "val", "--output-dir",
          str(tmp_path / "out"), "--quiet"]

  def err(path, *flags):
    assert cli.main(base + ["--results", str(path), *flags]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ")
    return lines[0]
  assert "missing.json not found" in err(tmp_path / "missing.json")
  (tmp_path / "bad.json").write_text("{not json")
  assert "bad.json is not valid JSON" in err(tmp_path / "bad.json")
  extra = tmp_path / "extra.json"
  extra.write_text(json.dumps({"meta": meta, "results": {**{t: [] for t in tokens}, "not_a_token": []}}))
  line = err(extra)
  assert "extra.json: 1 sample tokens are not in split 'val'" in line and "--allow-extra-samples" in line
  assert cli.main(base + ["--results", str(extra), "--allow-extra-samples"]) == 0
  assert sorted(os.listdir(tmp_path / "out")) == ["metrics_details.json", "metrics_summary.json"]
