"""Per-term gradient norms of the distillation loss at the student's 3D backbone, first steps of KD.

    python experiments/kd_grad_norms.py --workdir runs/kd_grad --scale demo --steps 5 \
        [--teacher-dir runs/demo/teacher] [--student student_h] [--reduce sum,mean]

L = L_gt + alpha * L_KD^Mamba + beta * L_KD^head (paper §III-D, eq. of the total loss). For each step
and each feature-KD reduction (`config.distill.feature_reduce`: "sum" over channels, the printed
equation, or "mean" over channels as a PyTorch mse_loss), prints the L2 norm of the gradient of each
weighted term with respect to the student's `backbone3d` parameters, then takes the ordinary KD step
(the update of `train.step.make_step` with the paper's KD method). Every reduction starts from the same student init and sees
the same batches. Without --teacher-dir the teacher is randomly initialised: the norms then only show
the scale of the terms, not a trained teacher's signal (the output says so). Writes
`<workdir>/kd_grad_norms.json` / `.md`.
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import List, Optional

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import common  # noqa: E402

TERMS = ("det", "feat", "head")


def _norm(tree) -> float:
  import jax
  import jax.numpy as jnp
  leaves = jax.tree.leaves(tree)
  return float(jnp.sqrt(sum(jnp.sum(jnp.square(x.astype(jnp.float32))) for x in leaves)))


def run_reduce(s_cfg, t_cfg, teacher_variables, train_ds, steps: int, reduce: str):
  """[{step, loss values, gradient norms per weighted term}] over the first `steps` KD steps."""
  import jax
  import jax.numpy as jnp
  from mambakd_jax import pipeline
  from mambakd_jax.distill import step as kd_step
  from mambakd_jax.models.initialize import fast_init
  from mambakd_jax.train import loop
  from mambakd_jax.train import step as train_step

  cfg = s_cfg.copy_and_resolve_references()
  cfg.distill.feature_reduce = reduce
  s_fns, t_fns = loop.detector_fns(cfg), loop.detector_fns(t_cfg)
  spec = kd_step.DistillSpec.from_config(cfg)
  sampler = loop.StepSampler(train_ds, int(cfg.train.batch_size), int(cfg.train.seed))
  total = loop.total_train_steps(cfg.train, sampler.steps_per_epoch)
  ex = pipeline.example_batch(train_ds)
  p_rng, s_rng = pipeline.student_keys(cfg)   # the keys of pipeline.distill_stage
  k_rng = pipeline.kd_params_key(cfg)
  t_shape = jax.eval_shape(lambda v, b: t_fns.apply(v, b, False, None)[0], teacher_variables, ex)
  method = kd_step.build(cfg, t_fns, t_shape)
  s_vars = s_fns.init(p_rng, ex)
  p_params = fast_init(lambda sv, tv, b, r: train_step.init_kd_params(method, s_fns, sv, t_fns, tv, b, r))(
      s_vars, teacher_variables, ex, k_rng)
  state = loop.create_state(cfg.train, s_vars, total, s_rng, {method.param_key: p_params})
  teacher_fwd = train_step.teacher_forward(t_fns)

  @jax.jit
  def weighted_grad(state, teacher_variables, batch, w):
    """Gradient of w . (L_gt, alpha L_feat, beta L_head): one compile serves every term and the step."""
    rng, step_rng = jax.random.split(state.rng)   # the rng use of train.step.make_step
    t_out = teacher_fwd(teacher_variables, batch)
    p_rng = jax.random.fold_in(step_rng, train_step.KD_RNG_FOLD)

    def loss_of(params):
      s_out, bs = s_fns.apply({"params": params["detector"], "batch_stats": state.batch_stats}, batch,
                              True, step_rng)
      l_gt, _ = s_fns.loss(s_out, batch)
      kd = method.loss(params["projector"], s_out, t_out, batch, p_rng)[1]
      vals = jnp.stack([l_gt, spec.alpha * kd["kd_feat"], spec.beta * kd["kd_head"]])
      return jnp.dot(w, vals), (vals, kd["kd_num_common"], bs)

    (_, aux), grads = jax.value_and_grad(loss_of, has_aux=True)(state.params)
    return grads, aux, rng

  @jax.jit
  def apply(state, grads, loss, bs, rng):
    return state.apply_gradients_if_finite(grads, loss, bs, rng)

  rows = []
  eye = jnp.eye(len(TERMS), dtype=jnp.float32)
  for step in range(steps):
    _, batch = sampler.batch(step)
    per_term = []
    for i in range(len(TERMS)):
      g, (vals, n_common, bs), rng = weighted_grad(state, teacher_variables, batch, eye[i])
      per_term.append(g)
    row = {"step": step, "num_common": int(n_common)}
    for i, name in enumerate(TERMS):
      row[f"loss_{name}"] = float(vals[i])
      row[f"grad_{name}"] = _norm(per_term[i]["detector"]["backbone3d"])
    rows.append(row)
    # The KD step: the total gradient is the sum of the three (the loss is linear in the terms).
    total = jax.tree.map(lambda *g: sum(g), *per_term)
    state = apply(state, total, jnp.sum(vals), bs, rng)
  return rows


def main(argv: Optional[List[str]] = None) -> int:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  common.add_common_args(p)
  p.set_defaults(steps=5, seeds="1")
  p.add_argument("--student", default="student_h")
  p.add_argument("--teacher-dir", default="", help="teacher workdir with a checkpoint (default: random init)")
  p.add_argument("--reduce", default="sum,mean", help="comma list of feature_reduce values")
  a = p.parse_args(argv)
  import jax
  from mambakd_jax import pipeline
  from mambakd_jax.train import loop

  reduces = [r.strip() for r in a.reduce.split(",") if r.strip()]
  bad = [r for r in reduces if r not in ("sum", "mean")]
  if bad:
    p.error(f"--reduce: unknown {bad}; choose from sum, mean")
  seed = common.parse_seeds(a.seeds)[0]
  s_cfg = common.configure(a.student, a)
  s_cfg.train.seed = seed
  s_cfg.distill.method = "ours"
  t_cfg = pipeline.teacher_config(s_cfg)
  train_ds, _ = common.datasets(s_cfg, a.workdir)
  if a.teacher_dir:
    _, t_vars = pipeline.restore_variables(a.teacher_dir)
    teacher = a.teacher_dir
  else:
    t_vars = loop.detector_fns(t_cfg).init(jax.random.PRNGKey(0), pipeline.example_batch(train_ds))
    teacher = "random init (norms show the terms' scale only)"
  results = {r: run_reduce(s_cfg, t_cfg, t_vars, train_ds, int(a.steps), r) for r in reduces}
  md = [common.header_lines("KD gradient norms at the student's 3D backbone", argv),
        f"Student `{a.student}`, scale `{a.scale}`, seed {seed}, teacher: {teacher}. "
        f"alpha = {s_cfg.distill.alpha}, beta = {s_cfg.distill.beta}; each norm is of the weighted term.\n"]
  for r, rows in results.items():
    md.append(f"\n## feature_reduce = {r}\n")
    md.append(common.markdown_table(
        ["step", "L_gt", "alpha L_feat", "beta L_head", "norm g_det", "norm g_feat", "norm g_head", "g_feat / g_det",
         "I_common"],
        [[x["step"], x["loss_det"], x["loss_feat"], x["loss_head"], x["grad_det"], x["grad_feat"], x["grad_head"],
          x["grad_feat"] / max(x["grad_det"], 1e-12), x["num_common"]] for x in rows]))
  text = "\n".join(md)
  print(text)
  paths = common.write_results(a.workdir, "kd_grad_norms", {"student": a.student, "scale": a.scale, "seed": seed,
                                                             "teacher": teacher, "results": results}, text)
  print(f"wrote {paths['json']}")
  return 0


if __name__ == "__main__":
  from mambakd_jax.hostmem import reexec_with_malloc_tunables
  reexec_with_malloc_tunables()
  raise SystemExit(main())
