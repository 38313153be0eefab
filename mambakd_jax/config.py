"""The one config schema of the project (ml_collections), shared by every `configs/*.py` file.

A config file calls `make_config(arg, **pruning)` and returns it, e.g. `configs/student_h.py`:

    def get_config(arg=None):
      return make_config(arg, name="student_h", width_3db=0.75, width_bb=0.5, width_dh=0.5, depth_3db=0.25)

`arg` picks the scale: "demo" (default: the embedded synthetic dataset, tiny widths, runs on a laptop
CPU), "nuscenes" (the paper's nuScenes geometry and widths), "livox" (the custom/Livox format with
the paper's 3 classes at the demo's widths and grid: by default the embedded Livox-Legged-like world,
runs on a laptop CPU), "livox_paper" (the custom format at the paper's widths on a 76.8 m grid, for
real Livox-Legged-like data on an accelerator), "tiny" (unit tests). Pruning multipliers follow the paper's Table
("Model Compression Results"): width = channels of 3DB / BB / DH, depth = number of Mamba layers
of the 3DB; the BEV backbone depth is fixed. How each multiplier maps to concrete layer counts is
decided in `apply_pruning` and documented there.
"""

from __future__ import annotations

import math
from typing import Optional

import ml_collections

NUSCENES_CLASSES = (
    "car", "truck", "construction_vehicle", "bus", "trailer",
    "barrier", "motorcycle", "bicycle", "pedestrian", "traffic_cone",
)
LIVOX_CLASSES = ("Pedestrian", "Car", "Motorcyclist")
SCALES = ("demo", "nuscenes", "livox", "livox_paper", "tiny")
# Scales whose models are the paper's with every channel count divided (`_demo_div`) and whose
# schedules fit a laptop CPU.
SMALL_SCALES = ("demo", "livox", "tiny")
CUSTOM_SCALES = ("livox", "livox_paper")   # the custom (Livox-style) data format, 3 classes


_REQUIRED = object()


def knob(cfg, key: str, default=_REQUIRED):
  """cfg[key] when the (Config)dict has it, else `default` (attribute lookup for other objects);
  without a default a missing key is a KeyError naming it (the default lives in this module)."""
  try:
    has = key in cfg
    value = cfg[key] if has else default
  except TypeError:
    value = getattr(cfg, key, default)
  if value is _REQUIRED:
    raise KeyError(f"config key {key!r} is missing (see mambakd_jax/config.py for its default)")
  return value


def _data_config(scale: str) -> ml_collections.ConfigDict:
  d = ml_collections.ConfigDict()
  d.name = "synthetic"            # synthetic | nuscenes | custom
  d.root = ""                     # dataroot; "" = <workdir>/data for the synthetic set
  d.version = "v1.0-trainval"
  d.train_split = "train"
  d.val_split = "val"
  d.subset = 1.0                  # fraction of the training samples (the paper's 20% runs: 0.2)
  d.labelled_fraction = 1.0       # fraction of those whose labels are kept; the rest train only through KD
                                  #   (with distill.box_source teacher / union); data/pipeline.py
  d.class_names = list(NUSCENES_CLASSES)
  d.num_point_features = 5        # x, y, z, intensity, time lag
  d.max_sweeps = 10
  d.point_cloud_range = [-54.0, -54.0, -5.0, 54.0, 54.0, 3.0]
  d.voxel_size = [0.3, 0.3, 0.25]
  d.max_points = 300_000          # P: points per sample after padding
  d.max_voxels = 60_000           # V: voxels per sample after padding
  d.max_boxes = 128               # M: GT boxes per sample after padding
  # Capacity buckets (data/buckets.py): a batch is cut to the smallest of these fractions of V / P
  # that holds its largest sample, so compute follows the real voxel count; [] = always V / P.
  d.capacity_buckets = [0.125, 0.15, 0.1875, 0.25, 0.375, 0.5, 0.75, 1.0]
  d.num_workers = 2
  d.seed = 0
  # Synthetic world (used when name == "synthetic").
  d.synthetic = ml_collections.ConfigDict()
  d.synthetic.scenes = 12
  d.synthetic.samples_per_scene = 10
  d.synthetic.val_scenes = 3
  d.synthetic.sweeps = 3
  d.synthetic.seed = 0
  d.synthetic.range_m = 50.0
  d.synthetic.beams = 32
  d.synthetic.azimuth_steps = 1024
  d.synthetic.objects_per_scene = 24  # annotated objects per scene (at least one of every class)
  d.synthetic.workers = 2             # processes used to simulate scenes
  # Augmentation (OpenPCDet / LION nuScenes recipe).
  a = ml_collections.ConfigDict()
  a.enabled = True
  a.gt_sampling = True
  a.sample_groups = {"car": 2, "truck": 3, "construction_vehicle": 7, "bus": 4, "trailer": 6,
                     "barrier": 2, "motorcycle": 6, "bicycle": 6, "pedestrian": 2,
                     "traffic_cone": 2}
  a.min_points_in_gt = 5
  a.flip = ("x", "y")
  a.rotation = [-0.78539816, 0.78539816]
  a.scaling = [0.9, 1.1]
  a.translate_std = [0.5, 0.5, 0.5]
  a.fade_epochs = 4               # GT sampling switched off for the last N epochs
  d.augment = a

  if scale in ("demo", "tiny"):
    d.point_cloud_range = [-25.6, -25.6, -3.0, 25.6, 25.6, 1.0]
    d.voxel_size = [0.4, 0.4, 0.25]       # grid 128 x 128 x 16
    d.max_sweeps = 3
    d.max_points = 40_000
    d.max_voxels = 9_216          # measured: <= 8,225 voxels per augmented demo sample (2 epochs x 90)
    d.capacity_buckets = [0.75, 1.0]  # 6,912 for batches whose largest sample has <= 6,912 voxels
    d.max_boxes = 48
    d.augment.fade_epochs = 1
    d.augment.sample_groups = {k: 1 for k in d.augment.sample_groups}
  if scale == "tiny":
    d.point_cloud_range = [-12.8, -12.8, -3.0, 12.8, 12.8, 1.0]
    d.voxel_size = [0.4, 0.4, 0.5]        # grid 64 x 64 x 8
    d.max_points = 8_000
    d.max_voxels = 2_048
    d.max_boxes = 16
    d.capacity_buckets = []       # one static shape: the tests compile each step once
    d.synthetic.scenes = 2
    d.synthetic.samples_per_scene = 3
    d.synthetic.val_scenes = 1
    d.synthetic.sweeps = 2
    d.synthetic.range_m = 14.0
    d.synthetic.beams = 16
    d.synthetic.azimuth_steps = 512
    d.synthetic.objects_per_scene = 12
    d.synthetic.workers = 1
  if scale in CUSTOM_SCALES:
    d.name = "custom"
    d.class_names = list(LIVOX_CLASSES)
    d.max_sweeps = 1
    d.val_split = "test"            # the world's splits (ImageSets/train.txt, test.txt)
  if scale == "livox_paper":
    # Geometry for a legged robot with Mid-360s (40 m range at 10 % reflectivity): a 76.8 m square
    # around the robot and 8 m of height from 3 m below the sensors (ground at ~ -0.7 m) to 5 m above;
    # at 0.3 x 0.3 x 0.25 m the grid is 256 x 256 x 32 (z: 32 cells, as the nuScenes grid the
    # model's window shapes assume).
    d.point_cloud_range = [-38.4, -38.4, -3.0, 38.4, 38.4, 5.0]
    d.voxel_size = [0.3, 0.3, 0.25]
    d.max_points = 40_000          # measured on the default world: <= 30k returns of 3 sensors per frame
    d.max_voxels = 12_000          # measured: <= 5.3k occupied voxels per frame (before augmentation)
    d.capacity_buckets = [0.5, 1.0]  # 6,144 for frames of <= 6,144 voxels, else 12,000
    d.max_boxes = 64               # ~8 labelled objects per frame (paper: 7.8) + GT sampling
  if scale == "livox":
    # The demo's grid (128 x 128 x 16 cells of 0.4 x 0.4 x 0.25 m, the window shapes of the demo
    # models) around the robot: 51.2 m square, z from 0.5 m below the ground (~ -0.7 m in the robot
    # frame) to 2.8 m above the top sensor.
    d.point_cloud_range = [-25.6, -25.6, -1.2, 25.6, 25.6, 2.8]
    d.voxel_size = [0.4, 0.4, 0.25]
    # Measured on the default world, 2 augmented epochs of the 192 training frames: <= 26.7k points
    # and <= 5,344 voxels (median 3,529) and <= 18 boxes per sample (mean 11.6; test frames 9.6).
    d.max_points = 32_000
    d.max_voxels = 6_144
    d.capacity_buckets = []        # one static shape: every rung would be one more compile per step
    d.max_boxes = 32
    d.augment.fade_epochs = 1
  if scale in CUSTOM_SCALES:
    d.augment.gt_sampling = True
    d.augment.sample_groups = {"Pedestrian": 2, "Car": 2, "Motorcyclist": 4}
    # The embedded Livox-Legged-like world (data/livox_world.py), generated into <workdir>/data
    # when root == "". Labels are kept inside the xy extent of point_cloud_range.
    d.livox_world = ml_collections.ConfigDict()
    d.livox_world.scenes = 60                # scenes of frames_per_scene frames; split by scene
    d.livox_world.frames_per_scene = 4
    d.livox_world.test_scenes = 12           # 4 : 1 as the paper's 2,000 train / 500 test
    d.livox_world.seed = 0
    d.livox_world.sensors = 3                # Mid-360s on the robot (top, front, rear)
    d.livox_world.points_per_second = 200_000
    d.livox_world.frame_dt = 0.5             # s between the frames of a scene
    # Objects / clutter within this distance of the robot: at `livox` the grid's half extent (+ 0.4 m);
    # labels outside the grid's xy extent are dropped.
    d.livox_world.place_radius = 26.0 if scale == "livox" else 35.0
    d.livox_world.objects_per_scene = 10.0   # mean annotated objects placed per scene
    d.livox_world.min_points = 3             # returns needed to label an object
    d.livox_world.workers = 2
  return d


def _demo_div(scale: str) -> int:
  """Demo and livox scales: the paper's architecture with every channel count divided by 4 (tiny: by 8),
  windows / groups fitted to their 128 x 128 x 16 grid; 1 at the paper's scales."""
  return {"demo": 4, "livox": 4, "tiny": 8}.get(scale, 1)


def _vfe_config(scale: str) -> ml_collections.ConfigDict:
  v = ml_collections.ConfigDict()
  v.num_filters = [128, 128]
  if scale in SMALL_SCALES:
    div = _demo_div(scale)
    v.num_filters = [128 // div, 128 // div]
  return v


def _backbone3d_config(scale: str) -> ml_collections.ConfigDict:
  b = ml_collections.ConfigDict()
  b.type = "multi_branch"           # multi_branch | lion | sparse_conv
  b.branches = ("shallow", "deep")  # ablation: ("shallow",) or ("deep",)
  b.fusion = "sum"                  # "sum" (paper Fig. 2: x + shallow + deep) | "concat" (text: concat + fuse)
  b.feature_dim = 128
  b.num_blocks = 4
  b.depths = [2, 2, 2, 2]           # LION block depth of each deep branch
  b.shallow_layers = [1, 1, 1, 1]   # Mamba layers of each shallow branch
  b.window_shapes = [[13, 13, 32], [13, 13, 16], [13, 13, 8], [13, 13, 4]]   # (x, y, z)
  b.group_sizes = [4096, 2048, 1024, 512]
  b.block_down_scales = [2, 2, 2]   # LION-block internal merge stride (x, y, z)
  b.stage_down_z = 2                # merge along z between blocks (LION `dow`)
  b.out_window = [13, 13, 2]
  b.out_group_size = 256
  b.diffusion = True
  b.diff_scale = 0.2
  b.shift = True
  b.d_state = 16
  b.d_conv = 4
  b.expand = 2
  b.drop_path = 0.2
  b.scan_method = "auto"
  # True: a LIONLayer's x / y passes as one nn.scan (one compiled MambaBlock per layer). Off by default:
  # stacked, the demo teacher's gradient was 1.5x slower on CPU (20.1 s vs 13.2 s unstacked,
  # benchmarks/train_step.py, 2026-12-18) for no smaller executable.
  b.stack_directions = False
  # Static capacities: LION-block level l (after l internal merges) holds ceil(N * coarse_capacity**l)
  # voxels; backbone stages keep N. Real voxels that lose their slot are counted ("dropped_voxels").
  b.coarse_capacity = 0.5
  b.dow_strides_z = [2, 2, 2, 2]    # z stride of the dow after each block (set by apply_pruning)
  # Sparse-conv encoder (type "sparse_conv", the CenterPoint baseline): per level a strided
  # sparse conv (kernel = stride, zyx; none at [1,1,1]) then `conv_blocks` submanifold res blocks.
  b.conv_channels = [16, 32, 64, 128]
  b.conv_blocks = [2, 2, 2, 2]     # SparseBasicBlocks per level (VoxelResBackBone8x)
  b.conv_strides = [[1, 1, 1], [2, 1, 1], [2, 1, 1], [2, 1, 1]]
  b.conv_out_channels = 128
  b.conv_out_stride = [2, 1, 1]
  if scale in SMALL_SCALES:
    div = _demo_div(scale)
    b.feature_dim = 128 // div
    b.window_shapes = [[8, 8, 16], [8, 8, 8], [8, 8, 4], [8, 8, 2]]
    b.group_sizes = [512, 256, 128, 64]
    b.out_window = [8, 8, 1]
    b.out_group_size = 64
    b.conv_channels = [16 // (div // 2), 32 // (div // 2), 64 // div, 128 // div]
    b.conv_blocks = [1, 1, 2, 2]
    b.conv_out_channels = 128 // div
  if scale == "tiny":
    b.num_blocks = 2
    b.depths = [1, 1]
    b.shallow_layers = [1, 1]
    b.window_shapes = [[8, 8, 8], [8, 8, 4]]
    b.group_sizes = [64, 32]
    b.out_window = [8, 8, 2]
    b.out_group_size = 32
    b.drop_path = 0.0
    b.dow_strides_z = [2, 2]
    b.conv_blocks = [1, 1, 1, 1]
    b.conv_strides = [[1, 1, 1], [2, 1, 1], [2, 1, 1], [1, 1, 1]]
    b.conv_out_stride = [1, 1, 1]
  return b


def _bev_config(scale: str) -> ml_collections.ConfigDict:
  bev = ml_collections.ConfigDict()
  bev.layer_nums = [1, 2, 2]
  bev.layer_strides = [1, 2, 2]
  bev.num_filters = [128, 128, 256]
  bev.upsample_strides = [0.5, 1, 2]
  bev.num_upsample_filters = [128, 128, 128]
  # Inference: the first block's first 3x3 conv and 1x1 shortcut on the occupied BEV cells only
  # (the same parameters and sums; False: dense, as in training).
  bev.occupied_first = True
  if scale in SMALL_SCALES:
    div = _demo_div(scale)
    bev.num_filters = [128 // div, 128 // div, 256 // div]
    bev.num_upsample_filters = [128 // div] * 3
  return bev


def _head_config(scale: str) -> ml_collections.ConfigDict:
  h = ml_collections.ConfigDict()
  h.type = "transfusion"            # transfusion | center
  h.num_proposals = 200
  h.hidden_channel = 128
  h.num_heads = 8
  h.ffn_channel = 256
  h.feature_map_stride = 2
  h.query_radius = 20
  h.gaussian_overlap = 0.1
  h.min_radius = 2
  h.nms_kernel_size = 3
  h.shared_conv_channel = 64        # CenterHead shared conv; also TransFusion SeparateHead hidden width
  h.code_weights = [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.2, 0.2]
  h.loss_weights = {"cls": 1.0, "bbox": 0.25, "hm": 1.0, "iou": 0.5}
  h.score_thresh = 0.0
  h.post_center_range = [-61.2, -61.2, -10.0, 61.2, 61.2, 10.0]
  h.max_detections = 200
  h.nms_thresh = 0.2                # CenterHead rotated-NMS IoU threshold
  # TransFusion details (OpenPCDet / DSVT nuScenes): Hungarian cost weights, IoU score
  # rectification, classes without local-max suppression at query init, and the classes that get
  # their own rotated NMS at decode time (all other classes: no NMS).
  h.hungarian_costs = {"cls": 0.15, "reg": 0.25, "iou": 0.25}
  h.iou_rectifier = 0.5
  h.no_suppress_class_names = ["pedestrian", "traffic_cone"]
  h.nms_class_names = ["pedestrian", "traffic_cone"]
  h.class_nms_thresh = 0.175
  # CenterHead (single task over all classes): code order (dx_off, dy_off, z, log dx, log dy,
  # log dz, cos, sin, vx, vy) with OpenPCDet's nuScenes code weights; losses hm + 0.25 * L1.
  h.center_code_weights = [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.2, 0.2, 1.0, 1.0]
  h.center_loss_weights = {"cls": 1.0, "loc": 0.25}
  h.center_score_thresh = 0.1
  if scale in SMALL_SCALES:
    div = _demo_div(scale)
    h.hidden_channel = 128 // div
    h.ffn_channel = 256 // div
    h.num_heads = 2
    h.num_proposals = 64
    h.query_radius = 6
    h.shared_conv_channel = 64 // div
    h.post_center_range = [-30.0, -30.0, -10.0, 30.0, 30.0, 10.0]
    h.max_detections = 64
  if scale == "tiny":
    h.num_proposals = 16
    h.max_detections = 16
    h.query_radius = 3
  return h


def _model_config(scale: str) -> ml_collections.ConfigDict:
  """The unpruned model of `scale`, one builder per component; `make_config` then applies the pruning."""
  m = ml_collections.ConfigDict()
  m.vfe = _vfe_config(scale)
  m.backbone3d = _backbone3d_config(scale)
  m.bev = _bev_config(scale)
  m.head = _head_config(scale)
  m.pruning = ml_collections.ConfigDict(
      {"width_3db": 1.0, "width_bb": 1.0, "width_dh": 1.0, "depth_3db": 1.0})
  return m


def _train_config(scale: str) -> ml_collections.ConfigDict:
  t = ml_collections.ConfigDict()
  t.seed = 0
  t.batch_size = 16                 # global batch (split over devices)
  t.epochs = 36
  t.steps = -1                      # -1: derive from epochs and dataset size
  t.lr = 0.003
  t.weight_decay = 0.05
  t.betas = [0.9, 0.99]
  t.moms = [0.95, 0.85]
  t.pct_start = 0.4
  t.div_factor = 10.0
  t.grad_clip = 35.0
  t.ckpt_every_steps = 500
  t.keep_checkpoints = 3
  t.log_every_steps = 50
  t.eval_every_epochs = 4
  t.max_nonfinite_in_row = 5
  t.mesh_axes = ("data",)
  # Forward in "bfloat16" (activations) with float32 params / optimiser state (train/loop.py
  # `mixed_precision`), for accelerators; "float32" everywhere by default.
  t.compute_dtype = "float32"
  if scale in SMALL_SCALES:
    # Demo: the student schedule of the default `run` (with the shipped teacher): 200 steps (4.4 epochs),
    # the shortest after which the students detect and KD showed on mAP (3 seeds, docs/results.md); 15.2
    # min end to end measured on a 2-core VM with an empty XLA cache (README "What the main job does").
    # --config.train.steps=8 is a smoke run of the whole pipeline; -1 trains `epochs` full epochs.
    t.batch_size = 2
    t.epochs = 6
    t.steps = 200
    t.lr = 0.003
    t.ckpt_every_steps = 50
    t.log_every_steps = 5
    t.eval_every_epochs = 2
  if scale == "livox":
    t.eval_every_epochs = 1         # 96 steps per epoch of the world's 192 training frames: the curve
  if scale == "tiny":
    t.batch_size = 2
    t.epochs = 1
    t.steps = 4
    t.ckpt_every_steps = 2
    t.log_every_steps = 1
    t.eval_every_epochs = 1000      # validate only after the last step
  return t


def _distill_config() -> ml_collections.ConfigDict:
  k = ml_collections.ConfigDict()
  k.method = "ours"                 # ours | none | fitnet | mimic | fg | sparsekd | pointdistiller | itkd
  k.alpha = 1.0                     # weight of the box-aware Mamba feature KD
  k.beta = 0.5                      # weight of the head KD
  k.box_aware = True                # False: the "naive" all-voxel variant
  k.box_source = "gt"               # KD regions: "gt" boxes (the paper), "teacher" detections scoring
                                    #   >= teacher_box_score (no labels needed), or their "union"
  k.teacher_box_score = 0.3
  k.projector = "mamba"             # mamba | mlp | transformer | conv1x1
  k.feature_source = "final"        # "final" or "block<i>" (output of backbone block i)
  k.feature_reduce = "mean"         # L_KD^Mamba per voxel: "mean" over channels (1/C of the printed
                                    #   equation, as a PyTorch mse_loss; chosen by a 3-seed demo run,
                                    #   distill/losses.py) or "sum" over channels (the printed equation)
  k.head_weights = {"cls": 1.0, "reg": 1.0, "hm": 1.0}
  k.baseline = ml_collections.ConfigDict()   # method-specific knobs (see distill/baselines.py)
  kb = k.baseline
  kb.bev_feature = "bev"            # BEV map distilled by fitnet/mimic/fg/itkd: "bev" | "bev_in"
  kb.voxel_feature = "final"        # voxels distilled by pointdistiller: "final" | "block<i>"
  kb.fitnet_weight = 1.0
  kb.mimic_weight = 0.1             # SparseKD `mode: rois` weight
  kb.mimic_grid = 7
  kb.fg_weight = 0.01               # FG's --ilw
  kb.fg_soft = False
  kb.sparsekd_hm_weight = 15.0      # cp-voxel-xs_sparsekd.yaml
  kb.sparsekd_reg_weight = 0.2
  kb.sparsekd_tgi = True            # teacher-guided init (first-N narrowing of the teacher) of the student
  kb.sparsekd_label_kd = True       # teacher boxes above score_thresh fill the student's free GT slots
  kb.sparsekd_score_thresh = 0.6    # label KD: teacher score threshold (every class; [0.6]*3 in SparseKD)
  kb.sparsekd_label_gt_iou = 0.1    # label KD: skip teacher boxes over this BEV IoU with a same-class GT
                                    #   (>= 1 or < 0: no check, as SparseKD)
  kb.match_radius = 2.0             # heatmap cells: GT centre -> nearest query (reg / head KD)
  kb.pd_weight = 1.0
  kb.pd_num_voxels = 256            # PointDistiller: important voxels (paper PP: 6000)
  kb.pd_k = 16                      # neighbours (paper: 128)
  kb.pd_temperature = 0.01
  kb.pd_dim = 32
  kb.itkd_lambda = 0.5              # L = lambda KD + (1 - lambda) det
  return k


def make_config(arg: Optional[str] = None, *, name: str = "teacher", width_3db: float = 1.0,
                width_bb: float = 1.0, width_dh: float = 1.0,
                depth_3db: float = 1.0) -> ml_collections.ConfigDict:
  """Builds a complete config. `arg` is the scale (see module docstring); default "demo"."""
  scale = (arg or "demo").strip()
  if scale not in SCALES:
    raise ValueError(f"unknown config scale {scale!r}; choose one of {SCALES}")
  c = ml_collections.ConfigDict()
  c.name = name
  c.scale = scale
  c.data = _data_config(scale)
  c.model = _model_config(scale)
  c.train = _train_config(scale)
  c.distill = _distill_config()
  c.teacher = ml_collections.ConfigDict()
  c.teacher.config = "teacher"      # name of a configs/<name>.py
  c.teacher.ckpt = ""               # a checkpoint dir, or builtin:<name> for one shipped in mambakd_jax/assets
                                    #   (experiments/ship_teacher.py); "" = train it in <workdir>/teacher
  c.teacher.train_steps = -1        # steps when the teacher is trained by the run (-1: config.train.steps)
  c.teacher.train_lr = -1.0         # its peak learning rate then (-1: config.train.lr)
  c.eval = ml_collections.ConfigDict()
  c.eval.num_bev_pictures = 4
  c.eval.livox_distance = 2.0
  c.eval.livox_min_recall = 0.1       # nuScenes-style AP clipping for the Livox AP (0 = plain AP)
  c.eval.livox_min_precision = 0.1
  c.eval.latency_runs = 20
  c.eval.latency_warmup = 3
  c.eval.complexity_staged = True     # --mode complexity times deploy/staged.py (False: the single-jit forward)
  if scale in SMALL_SCALES:
    c.eval.latency_runs = 5         # CPU demo: a median of 5 batch-1 runs is enough to compare models
    c.eval.latency_warmup = 1
  if scale in ("demo", "livox"):
    # Trained by the recipe below (README "What the main job does", "Data"), shipped by
    # experiments/ship_teacher.py; used when the run's teacher model and data config are its own.
    c.teacher.ckpt = f"builtin:teacher_{scale}"
    c.teacher.train_steps = 400     # the recipe of the shipped teacher
    c.teacher.train_lr = 0.003
  c.run = ml_collections.ConfigDict()
  c.run.student_without_kd = True   # also train the student alone for the comparison table
  # Where the run's steps compile before training (pipeline.announce_compiles): "process" in a child process that
  # writes the persistent cache, which this process then loads (a process that compiled runs its steps slower:
  # pipeline.compile_in_child; without a cache, on GPU/TPU or with several processes it acts as "off");
  # "threads" on two background threads beside the teacher's validation; "off" on the first call of each.
  c.run.precompile = "process"
  c.model.pruning.width_3db = width_3db
  c.model.pruning.width_bb = width_bb
  c.model.pruning.width_dh = width_dh
  c.model.pruning.depth_3db = depth_3db
  apply_pruning(c.model)
  # What the concrete widths/depths above were computed from (see `check_pruning`).
  c.model.pruning_applied = ml_collections.ConfigDict(c.model.pruning.to_dict())
  return c


def check_pruning(config: ml_collections.ConfigDict) -> None:
  """Raises ValueError when `config.model.pruning` was changed after the config was built.

  The multipliers are turned into concrete layer widths/depths by `make_config`, so a command-line
  override such as `--config.model.pruning.width_3db=0.5` would otherwise be silently ignored.
  """
  m = config.model
  if "pruning_applied" not in m:
    return
  for k in ("width_3db", "width_bb", "width_dh", "depth_3db"):
    if float(m.pruning[k]) != float(m.pruning_applied[k]):
      raise ValueError(
          f"config.model.pruning.{k} was overridden to {m.pruning[k]} after the config was built "
          f"(built with {m.pruning_applied[k]}); pruning multipliers set the layer widths when the "
          "config is made: pick a configs/student_*.py file, or write a config file that calls "
          "mambakd_jax.config.make_config(..., width_3db=..., width_bb=..., width_dh=..., depth_3db=...)")


def _scale_ch(c: int, w: float, multiple: int = 8) -> int:
  return max(multiple, int(round(c * w / multiple)) * multiple) if c >= multiple else max(1, int(round(c * w)))


def apply_pruning(m: ml_collections.ConfigDict) -> None:
  """Applies `m.pruning` to the concrete widths/depths in place.

  width_3db scales the VFE filters and the 3D backbone feature dim; width_bb scales every BEV
  backbone filter count; width_dh scales the head's hidden/ffn/shared channels (multiples of 8).

  depth_3db (delta) scales the number of Mamba layers of the 3D backbone (the BEV backbone depth
  is fixed). The paper does not say how; our mapping, for a teacher with n blocks:
    * blocks kept: n' = max(min(2, n), round(n * delta)); block j' of the student takes the
      window shape / group size of teacher block floor(j' * n / n'), and its dow z-stride is the
      product of the teacher strides it replaces, so the final grid (and the BEV input) is the
      teacher's;
    * deep branch LION depth: max(1, round(d * delta));
    * shallow branch Mamba layers: min(s, floor(2 * s * delta)) (its Conv3D + LayerNorm stay).
  At nuScenes scale (n = 4, d = 2, s = 1) this gives, in Mamba layers (x + y passes) incl. the
  final linear_out: delta 1 -> 4 MBBs x (4 deep + 1 shallow) + 1 = 21; delta 0.5 -> 2 MBBs x
  (2 + 1) + 1 = 7; delta 0.25 -> 2 MBBs x (2 + 0) + 1 = 5. Parameter counts against the paper's
  Table are in the README ("Pruning"); keeping all 4 blocks and only thinning them cannot reach
  the paper's 11.04 M for student-d (it stays >= 14.9 M), which is why whole blocks go.
  """
  p = m.pruning
  for k in ("width_3db", "width_bb", "width_dh", "depth_3db"):
    v = float(p[k])
    if not (0.0 < v <= 1.0) or math.isnan(v):
      raise ValueError(f"config.model.pruning.{k}={v} must be in (0, 1]")
  b = m.backbone3d
  m.vfe.num_filters = [_scale_ch(f, p.width_3db) for f in m.vfe.num_filters]
  b.feature_dim = _scale_ch(b.feature_dim, p.width_3db)
  b.conv_channels = [_scale_ch(f, p.width_3db) for f in b.conv_channels]
  b.conv_out_channels = _scale_ch(b.conv_out_channels, p.width_3db)
  delta = float(p.depth_3db)
  if delta < 1.0:
    n = int(b.num_blocks)
    for key in ("depths", "shallow_layers", "window_shapes", "group_sizes", "dow_strides_z"):
      if len(b[key]) != n:
        raise ValueError(f"config.model.backbone3d.{key} has {len(b[key])} entries, expected {n}")
    n2 = max(min(2, n), int(round(n * delta)))
    idx = [(j * n) // n2 for j in range(n2)]
    ends = idx[1:] + [n]
    b.dow_strides_z = [int(math.prod(b.dow_strides_z[i:e])) for i, e in zip(idx, ends)]
    b.depths = [max(1, int(round(b.depths[i] * delta))) for i in idx]
    b.shallow_layers = [min(int(b.shallow_layers[i]), int(math.floor(2 * b.shallow_layers[i] * delta)))
                        for i in idx]
    b.window_shapes = [list(b.window_shapes[i]) for i in idx]
    b.group_sizes = [int(b.group_sizes[i]) for i in idx]
    b.num_blocks = n2
  m.bev.num_filters = [_scale_ch(f, p.width_bb) for f in m.bev.num_filters]
  m.bev.num_upsample_filters = [_scale_ch(f, p.width_bb) for f in m.bev.num_upsample_filters]
  m.head.hidden_channel = _scale_ch(m.head.hidden_channel, p.width_dh)
  m.head.ffn_channel = _scale_ch(m.head.ffn_channel, p.width_dh)
  m.head.shared_conv_channel = _scale_ch(m.head.shared_conv_channel, p.width_dh)
  m.head.num_heads = max(1, min(m.head.num_heads, m.head.hidden_channel // 8))
