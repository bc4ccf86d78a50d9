# `gmld train --config pipelines/train-balm-split.yaml`: session 15's test of training on real
# scans. It fine-tunes the shipped weights on the north of the real BALM courtyard and validates
# on its south, scans never trained on:
#   B=../shared/data/balm_realworld; M="--truth $B/ground_truth.csv --truth-sessions a=session_a,b=session_b"
#   python tools/make_log_training_data.py $B/session_a.mcap $B/session_b $M --y-min 3 --out data/balm-north
#   python tools/make_log_training_data.py $B/session_a.mcap $B/session_b $M --y-max 1 --out data/balm-south
# (77 and 83 keyframes; the 17 between y = 1 and 3 m are in neither). The south's scans see
# walls that northern scans also saw, from other places: a held-out set of viewpoints, not of
# surfaces. The BALM data may be used for testing only (../shared/data/README.md), so weights
# trained on it are never shipped or committed: this run answers a question.
# The question and its rule, written before the first step: real training data closes (part of)
# the gap if the uniform average of the validated checkpoints (steps 250-1,000) gets an SVD
# recall at least 10 points (3 pairs of 30) above the shipped file's and an inlier ratio at
# least 2 points above it, both on the same 30 southern pairs of
#   python tools/eval_registration.py --max-pairs 30 --methods gmld --sim data/balm-south --balm none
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
  train_data: [data/balm-north]
  val_data: [data/balm-south]
  out: runs/balm-split15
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
