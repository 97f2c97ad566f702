name: synthetic-full-replay-1to1
seeds:
- 0
device: auto
protocol: independent
runs_dir: runs
results_dir: results
data:
  source: synthetic
  root: data/synthetic-full
  labels_tsv: scannetv2-labels.combined.tsv
  scenes:
  - scene0000
  - scene0001
  - scene0002
  - scene0003
  - scene0004
  - scene0005
  - scene0006
  - scene0007
  - scene0008
  - scene0009
  - scene0010
  - scene0011
  - scene0012
  - scene0013
  - scene0014
  - scene0015
  - scene0016
  - scene0017
  - scene0018
  - scene0019
  - scene0020
  - scene0021
  - scene0022
  - scene0023
  pretrain_scenes: rest
  pretrain_scene_range: null
  frame_step: 1
  pretrain_frame_step: 1
  pretrain_max_frames: null
  image_size:
  - 128
  - 160
  adapt_fraction: 0.8
  pretrain_test_fraction: 0.2
  on_bad_frame: error
  cache_dir: .cache/scenecl
synthetic:
  seed: 1
  pretrain_rooms: 40
  pretrain_frames_per_room: 60
  adaptation_scenes: 30
  sequences_per_scene: 3
  frames_per_sequence: 60
  depth_size:
  - 240
  - 320
  color_scale: 2
  shift:
    materials: 0.15
    illumination: 0.5
    view_dependent: 0.5
    sensor: 0.5
    viewpoint: 0.5
    clutter: 0.5
  revisit: 0.25
  pose_error:
    drift_cm: 2.0
    drift_deg: 0.5
    jitter_mm: 2.0
    jitter_deg: 0.1
  label_filt:
    boundary_px: 6.0
    unannotated: 0.1
  invalid_pose_fraction: 0.02
  noise: 1.0
  max_depth: 5.0
  workers: 0
mapping:
  voxel_size: 0.03
  truncation_voxels: 4.0
  depth_min: 0.1
  depth_max: 5.0
  measurement_prob: 0.6
  min_confidence: 0.0
  fallback: prediction
  block_count: 4000
  weight_threshold: 1.0
  label_stride: 0
  device: auto
model:
  name: fast_scnn
  num_classes: 40
  aux: false
  aux_weight: 0.4
  options: {}
  pretrained_checkpoint: null
pretrain:
  epochs: 10
  schedule_epochs: null
  batch_size: 8
  lr: 0.001
  lr_end: 1.0e-06
  poly_power: 0.9
  weight_decay: 0.0
  augment:
    color_jitter: 0.3
    hflip: true
    scale:
    - 0.75
    - 1.5
  num_workers: 0
  seed: 0
  per_seed: true
  log_mlflow: true
adapt:
  strategies:
  - replay
  rounds:
    replay: 2
  epochs: 8
  batch_size: 8
  lr_start: 1.0e-06
  lr_max: 0.05
  lr_end: 0.001
  warmup_fraction: 0.1
  momentum: 0.9
  weight_decay: 4.0e-05
  augment:
    color_jitter: 0.3
    hflip: true
    scale:
    - 0.75
    - 1.5
  replay:
    memory_size: null
    memory_fraction: 0.1
    ratio:
    - 1
    - 1
    scene_memory_size: 0
  urma:
    epochs: 10
    aux_decoders: 4
    dropout: 0.5
    lambda_ent: 1.0
    lambda_unc: 0.1
    aux_lr_mult: 10.0
    confident_top: 0.2
    lr: 0.001
    poly_power: 0.9
  plugin_args: {}
tracking:
  uri: null
  experiment: null
executor:
  kind: local
  address: null
  cpus_per_job: 1
  workers: null
  memory_per_job_gb: 3.0
  gpus_per_job: 0.0
  max_retries: 2
  on_error: stop
  wait_timeout_s: 30.0
