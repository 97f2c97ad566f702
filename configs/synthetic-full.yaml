# The held-out reference benchmark (`make full`): the default's generator, frozen by the
# calibration on the default's scenes, with a generator seed the calibration never saw, 24
# adaptation scenes and 3 seeds (each pre-trains its own network). Hours on 2 cores, resumable:
# rerun the same command after an interruption. Scenes 24-29 are generated as a reserve: if the
# scene-level 95% interval of 1-Pse - 1-Pred on the test frames is wider than +-2 points, list
# the next ones in data.scenes; the pre-training pool and the networks stay the same.
name: synthetic-full
seeds: [0, 1, 2]
device: auto
protocol: independent

data:
  source: synthetic
  root: data/synthetic-full
  scenes: [scene0000, scene0001, scene0002, scene0003, scene0004, scene0005, scene0006, scene0007,
           scene0008, scene0009, scene0010, scene0011, scene0012, scene0013, scene0014, scene0015,
           scene0016, scene0017, scene0018, scene0019, scene0020, scene0021, scene0022, scene0023]
  image_size: [128, 160]

synthetic:
  seed: 1               # never used in calibration (the dev set is seed 0)
  pretrain_rooms: 40
  pretrain_frames_per_room: 60
  adaptation_scenes: 30  # 24 listed in data.scenes, 6 in reserve
  sequences_per_scene: 3
  frames_per_sequence: 60
  depth_size: [240, 320]
  color_scale: 2
  # shift: the defaults of synthetic.shift, 0.5 of every factor's full strength, frozen by
  # `scenecl calibrate` on the default's scenes (results/calibration/)
  # realism factors at ScanNet-like magnitudes (README "Realism factors": values and sources)
  pose_error:            # poses as a reconstruction leaves them (BundleFusion: 1-2 cm ATE)
    drift_cm: 2.0
    drift_deg: 0.5
    jitter_mm: 2.0
    jitter_deg: 0.1
  label_filt:            # 2D labels like ScanNet's label-filt: holes at boundaries, unannotated
    boundary_px: 6.0
    unannotated: 0.1
  revisit: 0.25          # the last quarter of a sequence walks back along its path; 0: control

mapping:
  voxel_size: 0.03
  fallback: prediction

pretrain:
  epochs: 10             # ~8 min on 2 CPU cores (~45 s per epoch of 236 steps)
  batch_size: 8
  lr: 1.0e-3

adapt:
  # the oracles train on ground truth (GT-FT) and on GT-Pse (GT-Pse-FT): each scene's headroom
  strategies: [finetune, replay, urma, supervised, supervised_gt_pse]
  rounds: {replay: 2}    # 2-Pred → 3-Pred; fine-tuning one round (2-FT), as in the paper
  epochs: 8              # scene0000 adapts as with 10 epochs (test accuracy within 0.5 points)
  batch_size: 8
