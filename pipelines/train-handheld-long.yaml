# `gmld train --config pipelines/train-handheld-long.yaml`: pipelines/train-handheld.yaml's run
# continued to step 2,250 on the same data and settings. Start the run directory as a copy of
# that run's (`cp -r runs/cpu-t17 runs/cpu-u18`), so the trainer resumes exactly from its
# checkpoint.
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
  val_data: [data/val]
  out: runs/cpu-u18
  init_from: null   # resumes runs/cpu-u18/checkpoint.pt
  seed: 17
  steps: 2250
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
