# `gmld train --config pipelines/train-balm-split.yaml`: fine-tunes the shipped weights for
# 1,000 steps on the north of the real BALM courtyard and validates on its south, scans never
# trained on. Data:
#   B=../shared/data/balm_realworld; M="--truth $B/ground_truth.csv --truth-sessions a=session_a,b=session_b"
#   gmld dataset logs $B/session_a.mcap $B/session_b $M --y-min 3 --out data/balm-north
#   gmld dataset logs $B/session_a.mcap $B/session_b $M --y-max 1 --out data/balm-south
# The BALM data may be used for testing only (../shared/data/README.md): weights trained on it
# are never shipped or committed.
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
