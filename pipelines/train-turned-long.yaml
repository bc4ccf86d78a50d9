# `gmld train --config pipelines/train-turned-long.yaml`: pipelines/train-turned.yaml's run
# continued to step 3,000 on the same data and settings: the configuration of the shipped
# weights (docs/model.md). Start the run directory as a copy of that run's
# (`cp -r runs/cpu-y21 runs/cpu-z23`), so the trainer resumes exactly from its checkpoint.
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
