# `gmld train --config pipelines/train.yaml`: the default CPU configuration (2 cores, a few hours).
# Smaller than the paper's model: backbone width 16 (paper-size: 64), neighbour limits 32,
# clouds cropped to 40 m and at most 12k points during training. Learning rate 3e-4 decayed
# exponentially by 0.95 every 1000 steps (the paper's "5e-5 decayed by 0.05 every 7 steps" is
# ambiguous; a higher rate suits this short CPU schedule).
# Positives: keypoint patches of radius 0.6 m (session 6; was 2.4 m, the keypoint spacing, whose
# positives lie a median 2.1 m apart and whose training lowered the held-out inlier ratio from
# 7.4 % to 2.8 % over 1,750 steps; see docs/model.md). The transformation loss stays out of this
# schedule (warm-up 20,000 steps): with 0-7 % held-out SVD recall its matches were mostly wrong,
# and in session 11, from the sessions 7-10 weights, 1,000 steps with it (weight 1.0) validated
# worse than 1,000 without (docs/model.md).
# The file shipped in sessions 12-16 was the average of steps 1,250-3,000 of runs/cpu-r06c (this
# configuration), which began from the file shipped in sessions 7-10 (step 2,000 of
# runs/cpu-r06, itself begun from step 250 of runs/cpu-default; both in git history). Later
# files fine-tuned it further (pipelines/train-handheld*.yaml, train-turned*.yaml); the shipped
# one: docs/model.md.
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
  train_data: [data/train]
  val_data: [data/val]
  out: runs/cpu-r06
  init_from: gmld_logs/weights/gmld-cpu.pt   # continue from the shipped weights
  seed: 0
  steps: 20000
  lr: 0.0003
  lr_decay: 0.95
  lr_decay_every: 1000
  pair_max_distance: 10.0
  pair_min_overlap: 0.3
  crop_radius: 40.0
  max_points: 12000
  positive_radius: 0.6
  overlap_threshold: 0.3
  num_correspondences: 256
  checkpoint_every: 50
  transform_warmup_steps: 20000
  val_every: 250
  val_pairs: 30
