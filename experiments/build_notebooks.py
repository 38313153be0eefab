"""Builds experiments/quickstart.ipynb and experiments/distillation_explained.ipynb (nbformat v4).

    python experiments/build_notebooks.py

Both notebooks read MAMBAKD_NOTEBOOK_SCALE (default "tiny": every cell is fast enough for CI,
which executes quickstart.ipynb headless; use "demo" for meaningful numbers) and
MAMBAKD_NOTEBOOK_WORKDIR (default: a fresh temporary directory). Outputs are not stored.
"""

from __future__ import annotations

import os

import nbformat
from nbformat import v4

HERE = os.path.dirname(os.path.abspath(__file__))

SETUP = r'''
import os, sys, tempfile, time
# Make the repository importable when the package is not pip-installed (notebook run from experiments/).
for cand in (os.getcwd(), os.path.dirname(os.getcwd())):
  if os.path.isfile(os.path.join(cand, "mambakd_jax", "__init__.py")) and cand not in sys.path:
    sys.path.insert(0, cand)
os.environ.setdefault("MPLBACKEND", "Agg")
import numpy as np
import jax, jax.numpy as jnp
from mambakd_jax.compile_cache import enable_compilation_cache
enable_compilation_cache()   # persistent XLA cache ($MAMBAKD_XLA_CACHE): re-running a cell skips recompiling
SCALE = os.environ.get("MAMBAKD_NOTEBOOK_SCALE", "tiny")
WORKDIR = os.environ.get("MAMBAKD_NOTEBOOK_WORKDIR") or tempfile.mkdtemp(prefix="mambakd_nb_")
os.makedirs(WORKDIR, exist_ok=True)
print("scale:", SCALE, "| workdir:", WORKDIR, "| jax", jax.__version__, jax.devices())
'''


def md(s: str):
  return v4.new_markdown_cell(s.strip())


def code(s: str):
  return v4.new_code_cell(s.strip())


def quickstart() -> nbformat.NotebookNode:
  cells = [
      md("""
# mambakd_jax quickstart

Lightweight 3D object detection via Mamba-based knowledge distillation, in JAX/Flax.
This notebook runs the whole recipe on the embedded synthetic LiDAR dataset:

1. install, 2. generate synthetic data, 3. train a tiny teacher, 4. distil a pruned student
with the box-aware Mamba feature KD, 5. evaluate (nuScenes metrics), 6. look at BEV pictures.

At scale `tiny` (the default, used by CI) each training runs a handful of steps, so the numbers
are **not** meaningful; set `MAMBAKD_NOTEBOOK_SCALE=demo` for a laptop-sized run.
"""),
      md("""
## 1. Install

```bash
git clone <this repository> && cd mambakd_jax
pip install -e .                                   # jax, flax, optax, orbax, grain, ...
pip install --no-deps nuscenes-devkit==1.2.0       # only for the devkit cross-checks
```
On Colab, run `!pip install -e .` in the repository folder and restart the runtime.
"""),
      code(SETUP),
      md("## 2. Synthetic data\n\nA nuScenes-format dataroot (LiDAR sweeps, annotations, maps) is written into the workdir."),
      code(r'''
from mambakd_jax import pipeline
from mambakd_jax.config import make_config
teacher_cfg = make_config(SCALE, name="teacher")
train_ds, val_ds = pipeline.datasets(teacher_cfg, WORKDIR)      # generated once into WORKDIR/data
sample = val_ds.get_batch([0])
print(len(train_ds), "train /", len(val_ds), "val samples;", {k: v.shape for k, v in sample.items()})
'''),
      md("## 3. Train a tiny teacher\n\nThe multi-branch Mamba teacher (shallow + deep LION branches per block), evaluated on the validation split at the end."),
      code(r'''
t0 = time.time()
t_vars, t_res = pipeline.train_detector(teacher_cfg, os.path.join(WORKDIR, "teacher"), train_ds, val_ds, desc="teacher")
print(f"teacher: {t_res.steps_run} steps run in {time.time() - t0:.0f} s (resumed from step {t_res.resumed_from}); "
      f"last loss {float(t_res.last_metrics.get('loss', float('nan'))):.3f}")
'''),
      md("## 4. Distil a pruned student\n\n`student_h` (widths 0.75 / 0.5 / 0.5, depth 0.25) with the box-aware Mamba feature KD + head KD (`config.distill.method = 'ours'`)."),
      code(r'''
student_cfg = make_config(SCALE, name="student_h", width_3db=0.75, width_bb=0.5, width_dh=0.5, depth_3db=0.25)
t0 = time.time()
s_vars, s_res = pipeline.distill_student(student_cfg, teacher_cfg, t_vars, os.path.join(WORKDIR, "student_h_kd"),
                                         train_ds, val_ds)
print(f"student: {s_res.steps_run} steps run in {time.time() - t0:.0f} s; last KD feature loss "
      f"{float(s_res.last_metrics.get('kd_feat', float('nan'))):.4f}")
'''),
      md("## 5. Evaluate\n\nnuScenes detection metrics (mAP, NDS) on the synthetic validation split, computed at the end of each training (`history`)."),
      code(r'''
for name, res in (("teacher", t_res), ("student_h + KD", s_res)):
  last = res.history[-1] if res.history else {}
  print(f"{name:>15}: mAP {last.get('mAP', float('nan')):.4f}  NDS {last.get('NDS', float('nan')):.4f}")
from mambakd_jax.bench.complexity import count_params
print("params: teacher", count_params(teacher_cfg), "| student", count_params(student_cfg))
'''),
      md("## 6. BEV pictures\n\nGround truth in red, student predictions in blue (scores > 0.1)."),
      code(r'''
from IPython.display import Image, display
from mambakd_jax.eval.plots import bev_plot
det = jax.device_get(pipeline.forward_fn(student_cfg)(s_vars, sample))
pm, gm = np.asarray(det.mask[0], bool), sample["gt_mask"][0]
path = bev_plot(sample["points"][0][sample["point_mask"][0]], sample["gt_boxes"][0][gm], np.asarray(det.boxes[0])[pm],
                os.path.join(WORKDIR, "bev_student.png"), pred_scores=np.asarray(det.scores[0])[pm], score_thresh=0.1,
                title="student_h + KD, synthetic val sample 0")
display(Image(filename=path))
'''),
      md("""
## Next steps
* `python -m mambakd_jax.main --config configs/teacher.py` runs the whole pipeline at demo scale.
* `experiments/kd_methods.py`, `experiments/pruning.py`, `experiments/ablation_*.py` regenerate the
  paper's tables (demo scale here, `--scale nuscenes --subset 0.2` for the paper's setting).
* `mambakd_jax.deploy.Detector.load(workdir)` gives a warm, compiled detector for a robot loop.
"""),
  ]
  nb = v4.new_notebook(cells=cells)
  nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
  nb.metadata["language_info"] = {"name": "python"}
  return nb


def distillation_explained() -> nbformat.NotebookNode:
  cells = [
      md(r"""
# Box-aware latent feature distillation, visualised

The paper distils the Mamba backbone's voxel features only where it matters: inside the ground-truth
boxes. With $\mathcal{I}_{b_i}$ the voxels inside box $b_i$ and
$\mathcal{I}_{common} = \mathcal{I}_T \cap \mathcal{I}_S$ (valid voxels of teacher **and** student
inside $\bigcup_i \mathcal{I}_{b_i}$, matched by coordinate),

$$\mathcal{L}_{KD}^{Mamba} = \frac{1}{|\mathcal{I}_{common}|}\sum_{i \in \mathcal{I}_{common}}
\left\| \mathcal{F}_T[i,:] - \phi(\mathcal{F}_S[i,:]) \right\|_2^2 ,$$

with $\phi$ a lightweight Mamba projector. This notebook shows, on one synthetic scene, which
voxels are selected and how few they are compared with the "naive" all-voxel variant.
"""),
      code(SETUP),
      code(r'''
from mambakd_jax.config import make_config
from mambakd_jax.data.pipeline import make_dataset
from mambakd_jax.data.voxelize import spatial_shape
from mambakd_jax.distill.losses import voxels_in_boxes, box_aware_feature_kd, voxel_centres
from mambakd_jax.ops.voxels import SparseVoxels
cfg = make_config(SCALE)
d = cfg.data
ds = make_dataset(cfg, "val", train=False, workdir=WORKDIR, progress=False)
batch = ds.get_batch([0])
shape = spatial_shape(d.point_cloud_range, d.voxel_size)
V = batch["voxel_coords"].shape[1]
coords = np.concatenate([np.zeros((V, 1), np.int32), batch["voxel_coords"][0]], 1)
'''),
      md("## Voxels inside the GT boxes\n\nA voxel is selected when its cell overlaps one of its sample's GT boxes: its BEV cell meets the rotated box footprint and its z-extent meets the box's."),
      code(r'''
vox = SparseVoxels(jnp.zeros((V, 1)), jnp.asarray(coords), jnp.asarray(batch["voxel_mask"][0]), shape, 1)
gt_boxes, gt_mask = jnp.asarray(batch["gt_boxes"]), jnp.asarray(batch["gt_mask"])
inside = np.asarray(voxels_in_boxes(vox, gt_boxes, gt_mask, d.voxel_size, d.point_cloud_range))
valid = np.asarray(vox.mask)
print(f"valid voxels: {valid.sum()}, inside GT boxes: {inside.sum()} ({100 * inside.sum() / max(valid.sum(), 1):.1f} %),"
      f" GT boxes: {int(gt_mask.sum())}")
'''),
      code(r'''
from IPython.display import Image, display
from matplotlib.figure import Figure
from matplotlib.backends.backend_agg import FigureCanvasAgg
from mambakd_jax.eval.plots import box_corners_bev
xyz = np.asarray(voxel_centres(jnp.asarray(coords), d.voxel_size, d.point_cloud_range))
fig = Figure(figsize=(7, 7)); FigureCanvasAgg(fig); ax = fig.add_subplot(111)
ax.scatter(xyz[valid & ~inside, 0], xyz[valid & ~inside, 1], s=2, c="#9e9e9e", label="background voxels (not distilled)")
ax.scatter(xyz[inside, 0], xyz[inside, 1], s=6, c="#e41a1c", label="voxels in GT boxes (distilled)")
for c in box_corners_bev(np.asarray(batch["gt_boxes"][0][batch["gt_mask"][0]])):
  ax.plot(np.r_[c[:, 0], c[0, 0]], np.r_[c[:, 1], c[0, 1]], "k--", lw=1)
r = d.point_cloud_range
ax.set_xlim(r[0], r[3]); ax.set_ylim(r[1], r[4]); ax.set_aspect("equal"); ax.legend(loc="upper right", fontsize=8)
ax.set_title("Box-aware voxel selection (BEV)")
path = os.path.join(WORKDIR, "box_aware_selection.png"); fig.savefig(path, dpi=100)
display(Image(filename=path))
'''),
      md("""
## Teacher / student correspondence

Teacher and student share the voxelization, so the same coordinate means the same place.
Below the student keeps only 70 % of the teacher's voxels (as a pruned backbone with a different
voxel-diffusion pattern might); only voxels present in **both** and inside a box enter the loss.
"""),
      code(r'''
rng = np.random.default_rng(0)
C_T = 8
f_t = rng.normal(size=(V, C_T)).astype(np.float32) * valid[:, None]
keep = valid & (rng.uniform(size=V) < 0.7)
perm = rng.permutation(V)                       # the student stores its voxels in another order
student = SparseVoxels(jnp.asarray(f_t[perm] + 0.1 * rng.normal(size=(V, C_T)).astype(np.float32)),
                       jnp.asarray(coords[perm]), jnp.asarray(keep[perm]), shape, 1)
teacher = SparseVoxels(jnp.asarray(f_t), jnp.asarray(coords), jnp.asarray(valid), shape, 1)
for box_aware in (True, False):
  loss, n = box_aware_feature_kd(teacher, student, gt_boxes, gt_mask, d.voxel_size, d.point_cloud_range, box_aware)
  print(f"box_aware={box_aware!s:5}: |I_common| = {int(n):5d}, loss = {float(loss):.4f}")
print("expected |I_common| (box-aware):", int((inside & keep).sum()))
'''),
      md("""
With box-aware selection the loss concentrates on object voxels (a few percent of the scene), so
the projector and the student spend their capacity on object-level features instead of imitating
the teacher's background. The ablation `experiments/ablation_projector.py` compares this with the
naive all-voxel variant and with MLP / Transformer / 1x1-conv projectors.
"""),
  ]
  nb = v4.new_notebook(cells=cells)
  nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
  nb.metadata["language_info"] = {"name": "python"}
  return nb


def main() -> None:
  for name, nb in (("quickstart.ipynb", quickstart()), ("distillation_explained.ipynb", distillation_explained())):
    nbformat.validate(nb)
    path = os.path.join(HERE, name)
    with open(path, "w") as f:
      nbformat.write(nb, f)
    print("wrote", path)


if __name__ == "__main__":
  main()
