# The paper's protocol on real ScanNet (Frey et al., RA-L 2022). Point data.root at your export:
#   scenecl run --config configs/scannet.yaml data.root=/path/to/scannet
name: scannet
seeds: [0]
device: auto
protocol: independent

data:
  source: scannet
  root: data/scannet
  scenes: [scene0000, scene0001, scene0002, scene0003, scene0004]
  pretrain_scenes: rest
  pretrain_scene_range: [11, 706]   # scenes 11-707 of the paper (1-based)
  pretrain_frame_step: 100          # every 100th frame: ~25k frames
  frame_step: 1
  image_size: [320, 640]
  adapt_fraction: 0.8
  pretrain_test_fraction: 0.2       # 20k train / 5k test
  on_bad_frame: skip

mapping:
  voxel_size: 0.03
  depth_max: 5.0
  fallback: prediction

pretrain:
  epochs: 65             # stopped early at 65 ...
  schedule_epochs: 150   # ... of a 150-epoch poly schedule
  batch_size: 8
  lr: 1.0e-3
  lr_end: 1.0e-6
  poly_power: 0.9

adapt:
  strategies: [finetune, replay, urma]
  rounds: {replay: 2}    # 2-Pred → 3-Pred; fine-tuning one round (2-FT), as in the paper
  epochs: 50
  batch_size: 8
  lr_start: 1.0e-6
  lr_max: 0.05
  lr_end: 1.0e-3
  warmup_fraction: 0.1   # 5 of 50 epochs
  momentum: 0.9
  weight_decay: 4.0e-5
  replay:
    memory_fraction: 0.1   # N_M = 2000 of 20k
    ratio: [4, 1]
  urma:
    epochs: 10
