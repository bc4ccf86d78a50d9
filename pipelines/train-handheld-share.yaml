# `gmld train --config pipelines/train-handheld-share.yaml`: fine-tunes a weights file
# (init_from) for 1,500 steps on pipelines/train-handheld.yaml's data with the hand-held pairs
# drawn three times as often as their share (train_data_repeats [1, 3]). The starting file
# (init_from) is in git history:
#   git show 20636cc:gmld_logs/weights/gmld-cpu.pt > runs/s19/s18.pt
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
  train_data_repeats: [1, 3]
  val_data: [data/val]
  out: runs/cpu-w19
  init_from: runs/s19/s18.pt
  seed: 19
  steps: 1500
  threads: 2
  lr: 0.0003
  lr_decay: 0.95
  lr_decay_every: 1000
  pair_max_distance: 10.0
  pair_min_overlap: 0.3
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
