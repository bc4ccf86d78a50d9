# `gmld train --config pipelines/train-turned-long.yaml`: session 23's run z, which goes on
# with session 21's run y (pipelines/train-turned.yaml, the session-21 file's run) from its step
# 1,500 to step 3,000 on the same data and settings. The run directory starts as a copy of
# run y's:
#   cp -r runs/cpu-y21 runs/cpu-z23
# so the trainer resumes from run y's checkpoint (exact resume: as if run y had been
# configured for 3,000 steps). Its rule (written before its first step): docs/model.md,
# "Session 23"; it held, and the average of its validated steps 1,750-3,000 is shipped since
# session 24 (docs/model.md, "Session 24").
train:
  model:
    voxel: 0.3
    num_stages: 4
    init_dim: 16
    dense_dim: 64
    neighbor_limits: [32, 32, 32, 32]
    keypoint_k: 64
    keypoint_dilation: 2
    descriptor_dim: 256
    heads: 4
    layers: 3
    use_keypoints: true
    use_plane: true
  train_data: [data/train, data/train-handheld]
  train_data_repeats: [2, 1]
  val_data: [data/val]
  out: runs/cpu-z23
  init_from: runs/s21/s18.pt
  seed: 21
  steps: 3000
  threads: 2
  lr: 0.0003
  lr_decay: 0.95
  lr_decay_every: 1000
  pair_max_distance: 10.0
  pair_min_overlap: 0.3
  pair_min_turn_deg: 30.0
  crop_radius: 40.0
  max_points: 12000
  augment_roll_pitch_deg: 10.0
  positive_radius: 0.6
  overlap_threshold: 0.3
  num_correspondences: 256
  checkpoint_every: 50
  transform_warmup_steps: 20000
  val_every: 250
  val_pairs: 30
