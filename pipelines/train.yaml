# `gmld train --config pipelines/train.yaml`: the CPU configuration (2 cores) on the simulated
# HDL-64E training worlds. Data: `gmld dataset sim --out data/train` and
# `gmld dataset sim --out data/val --split val --length 600`.
# Smaller than the paper's model: backbone width 16 (paper: 64), neighbour limits 32, training
# clouds cropped to 40 m and at most 12k points. Learning rate 3e-4 decayed by 0.95 every 1000
# steps (an exponential reading of the paper's schedule). Positives are keypoint patches of
# radius 0.6 m (keypoints lie about 2.4 m apart, so wider patches make neighbouring keypoints
# each other's positives). The transformation loss waits 20,000 steps, so it stays out of a CPU
# schedule. Starts from the shipped weights. Why each differs from the paper: docs/method.md.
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
