"""Teachers shipped in mambakd_jax/assets (`--config.teacher.ckpt=builtin:NAME`, made by
experiments/ship_teacher.py): `pipeline.teacher_stage` loads one only when it was trained with the run's
teacher model and data config, else trains; and, once mambakd_jax/assets/teacher_demo exists, it is the
teacher of the main job's default config (demo: teacher_demo, livox: teacher_livox) and its recorded validation mAP
is re-computed."""

import json
import os

import pytest

from mambakd_jax import pipeline

# scale -> the data-config key a changed world is detected by.
SCALES = {"demo": "data.synthetic.scenes", "livox": "data.livox_world.scenes"}


def _shipped(scale):
  path = os.path.join(pipeline.ASSETS, f"teacher_{scale}")
  if not os.path.isdir(path):
    pytest.skip(f"no shipped {scale} teacher")
  return path


def _record(scale):
  with open(os.path.join(_shipped(scale), "metrics.json")) as f:
    return json.load(f)


@pytest.mark.parametrize("scale", sorted(SCALES))
def test_shipped_teacher_is_the_default_teacher(scale):
  shipped = _shipped(scale)
  cfg = pipeline.load_config_file("student_h", scale)
  assert cfg.teacher.ckpt == pipeline.BUILTIN + f"teacher_{scale}"
  assert pipeline.shipped_differences(pipeline.teacher_config(cfg), shipped) == []
  with open(os.path.join(shipped, "config.json")) as f:   # retraining in the run repeats its recipe
    shipped_train = json.load(f)["train"]
  assert shipped_train["steps"] == int(cfg.teacher.train_steps)
  assert shipped_train["lr"] == float(cfg.teacher.train_lr) == float(pipeline.teacher_config(cfg).train.lr)
  size = sum(os.path.getsize(os.path.join(r, n)) for r, _, ns in os.walk(shipped) for n in ns)
  assert size < 20 * 2 ** 20


@pytest.mark.parametrize("scale", sorted(SCALES))
def test_changed_data_trains_the_teacher_instead(scale):
  shipped = _shipped(scale)
  cfg = pipeline.load_config_file("student_h", scale)
  t_cfg = pipeline.teacher_config(cfg)
  key = SCALES[scale]
  sect, name = key.rsplit(".", 1)
  node = t_cfg
  for k in sect.split("."):
    node = node[k]
  node[name] = int(node[name]) + 1
  assert pipeline.shipped_differences(t_cfg, shipped) == [key]
  # Fewer training frames or labels for the student do not make the teacher another one.
  t_cfg = pipeline.teacher_config(cfg)
  t_cfg.data.subset, t_cfg.data.labelled_fraction = 0.5, 0.5
  assert pipeline.shipped_differences(t_cfg, shipped) == []


@pytest.mark.slow
@pytest.mark.parametrize("scale", sorted(SCALES))
def test_shipped_teacher_recorded_validation_map(tmp_path, scale):
  shipped = _shipped(scale)
  rec = _record(scale)
  cfg = pipeline.teacher_config(pipeline.load_config_file("student_h", scale))
  step, variables = pipeline.restore_model(cfg, shipped)
  assert step == rec["step"]
  _, val_ds = pipeline.datasets(cfg, str(tmp_path))
  n = int(rec["check"]["max_samples"])
  m = pipeline.evaluate(cfg, variables, val_ds, max_samples=n)
  assert m["num_samples"] == n
  assert rec["check"]["mAP"] >= 0.20     # the teacher detects (an untrained one scores ~0)
  assert rec["val"]["mAP"] >= 0.20
  # Another CPU may round the forward differently, which can move a detection across a threshold.
  assert abs(m["mAP"] - rec["check"]["mAP"]) <= 0.01, (m["mAP"], rec["check"])


def test_builtin_teacher_loaded_only_for_the_same_model_and_data(tmp_path, monkeypatch):
  """A fake shipped tiny teacher: loaded (the saved arrays) when the configs match; a changed data key,
  or a name that is not shipped, trains instead (with a warning)."""
  import jax
  import numpy as np
  from mambakd_jax.bench.complexity import frame_batch
  from mambakd_jax.train import loop
  from mambakd_jax.train.checkpoint import Checkpointer
  cfg = pipeline.load_config_file("student_h", "tiny")
  t_cfg = pipeline.teacher_config(cfg)
  variables = jax.device_get(loop.detector_fns(t_cfg).init(jax.random.PRNGKey(3), frame_batch(t_cfg, None)))
  ship = tmp_path / "assets" / "fake"
  with Checkpointer(str(ship / "checkpoints"), async_save=False) as ck:
    ck.save(7, variables, meta={"run": loop.run_signature(t_cfg, ("model",))})
  (ship / "config.json").write_text(t_cfg.to_json_best_effort())
  monkeypatch.setattr(pipeline, "ASSETS", str(tmp_path / "assets"))
  trained = []
  monkeypatch.setattr(pipeline, "train_detector",
                      lambda c, d, *a, **k: (trained.append(d) or {"params": {}}, loop.LoopResult(None, [], 0, None, {})))

  cfg.teacher.ckpt = "builtin:fake"
  got = pipeline.teacher_stage(cfg, str(tmp_path / "wd"), None, None)
  assert not trained and got.history is None and "fake" in got.eval_tag
  for a, b in zip(jax.tree.leaves(got.variables), jax.tree.leaves(variables)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))

  changed = cfg.copy_and_resolve_references()
  changed.data.synthetic.scenes = int(changed.data.synthetic.scenes) + 1
  assert pipeline.shipped_differences(pipeline.teacher_config(changed), str(ship)) == ["data.synthetic.scenes"]
  with pytest.warns(UserWarning, match="another config .*data.synthetic.scenes"):
    pipeline.teacher_stage(changed, str(tmp_path / "wd2"), None, None)
  cfg.teacher.ckpt = "builtin:absent"
  with pytest.warns(UserWarning, match="not in this installation"):
    pipeline.teacher_stage(cfg, str(tmp_path / "wd3"), None, None)
  assert trained == [str(tmp_path / "wd2" / "teacher"), str(tmp_path / "wd3" / "teacher")]


def test_teacher_train_steps_is_the_teachers_own_schedule():
  """`config.teacher.train_steps` > 0 is the teacher's train.steps when the run trains it (the
  students keep config.train.steps); -1 gives the teacher the run's schedule."""
  cfg = pipeline.load_config_file("student_h")
  assert int(cfg.teacher.train_steps) > 0
  t_cfg = pipeline.teacher_config(cfg)
  assert int(t_cfg.train.steps) == int(cfg.teacher.train_steps)
  assert int(cfg.train.steps) != int(cfg.teacher.train_steps)
  cfg.teacher.train_steps = -1
  assert int(pipeline.teacher_config(cfg).train.steps) == int(cfg.train.steps)
  cfg.teacher.train_lr = -1.0
  assert float(pipeline.teacher_config(cfg).train.lr) == float(cfg.train.lr)


def test_shipped_history_read_from_the_record(tmp_path):
  """A shipped teacher's recorded validation history (ship_teacher.py writes it) feeds the run's curves."""
  assert pipeline.shipped_history(str(tmp_path)) is None          # no metrics.json
  (tmp_path / "metrics.json").write_text(json.dumps({"step": 4}))
  assert pipeline.shipped_history(str(tmp_path)) is None          # none recorded
  hist = [{"epoch": 1, "step": 96, "mAP": 0.1}, {"epoch": 2, "step": 192, "mAP": 0.3}]
  (tmp_path / "metrics.json").write_text(json.dumps({"step": 192, "history": hist}))
  assert pipeline.shipped_history(str(tmp_path)) == hist
  (tmp_path / "metrics.json").write_text("{not json")
  assert pipeline.shipped_history(str(tmp_path)) is None
