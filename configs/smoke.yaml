# Tiny preset for tests and CI: two small scenes, ten small pre-training rooms, one adaptation
# epoch. Small but alive: pre-training beats the majority class on its test split (56% vs 33%
# pixel accuracy, mIoU 18% vs 2%; tests/test_pretrain.py) and every adapted network scores
# differently from 1-Pred. About 15 s of CPU to pre-train.
name: smoke
seeds: [0]
device: cpu
protocol: independent

data:
  source: synthetic
  root: .cache/smoke-data
  scenes: [scene0000, scene0001]
  image_size: [64, 96]

synthetic:
  seed: 0
  pretrain_rooms: 10             # 8 train / 2 test rooms: few rooms do not generalise at all
  pretrain_frames_per_room: 8
  adaptation_scenes: 2
  sequences_per_scene: 2
  frames_per_sequence: 15
  depth_size: [96, 128]
  color_scale: 2

mapping:
  voxel_size: 0.05

pretrain:
  epochs: 10             # 160 steps; 8 steps (2 epochs of batch 8) only learnt the majority class
  batch_size: 4
  lr: 5.0e-3

adapt:
  strategies: [finetune, replay, urma]
  rounds: 2              # every map-labelled strategy: also 3-FT, 3-Pse (finetune)
  epochs: 1
  batch_size: 4          # 2-5 steps per scene: batch 8 left scene0001 one warm-up step at lr_start
  urma:
    epochs: 2

online:                  # protocol=online: sequences of 11 adaptation frames, 3 chunks each
  chunk: 4
  steps: 2

executor:
  workers: 1             # jobs of a few seconds: one after another here (a worker starts in ~5 s)
