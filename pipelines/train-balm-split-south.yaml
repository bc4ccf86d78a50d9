# `gmld train --config pipelines/train-balm-split-south.yaml`: the second fold of session 15's
# test of training on real scans (the first: pipelines/train-balm-split.yaml, which says how the
# two data roots are made). It fine-tunes the shipped weights on the south of the real BALM
# courtyard (data/balm-south, 83 keyframes) and validates on its north (data/balm-north, 77),
# scans never trained on. Weights trained on BALM are never shipped or committed (the data may
# be used for testing only, ../shared/data/README.md).
# The rule, written before the first step, is the first fold's with the roots swapped: real
# training data closes (part of) the gap if the uniform average of the validated steps
# (250-1,000, kept in runs/balm-split15-south/validated/) gets an SVD recall at least 10 points
# (3 pairs of 30) above the shipped file's and an inlier ratio at least 2 points above it, both
# on the same 30 northern pairs of
#   python tools/eval_registration.py --max-pairs 30 --methods gmld --sim data/balm-north --balm none
# Otherwise the settings of pipelines/train.yaml (seed 15, 2 threads, 1,000 steps).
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
  train_data: [data/balm-south]
  val_data: [data/balm-north]
  out: runs/balm-split15-south
  init_from: gmld_logs/weights/gmld-cpu.pt   # continue from the shipped weights
  seed: 15
  steps: 1000
  threads: 2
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
