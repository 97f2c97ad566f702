# Tiny preset for tests and CI: two small scenes, a few pre-training rooms, one epoch.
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
  pretrain_rooms: 4
  pretrain_frames_per_room: 12
  adaptation_scenes: 2
  sequences_per_scene: 2
  frames_per_sequence: 15
  depth_size: [96, 128]
  color_scale: 2

mapping:
  voxel_size: 0.05

pretrain:
  epochs: 2
  batch_size: 8

adapt:
  strategies: [finetune, replay, urma]
  rounds: 2              # every map-labelled strategy: also 3-FT, 3-Pse (finetune)
  epochs: 1
  batch_size: 8
  urma:
    epochs: 2
