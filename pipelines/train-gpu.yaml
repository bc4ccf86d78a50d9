# `gmld train --config pipelines/train-gpu.yaml`: the paper-size model for one CUDA GPU:
# backbone width 64, decoder 256, neighbour limits 57 (the 0.8 quantile of neighbourhood sizes
# on HDL-64E keyframes), whole clouds (no crop, no point cap), the training worlds of
# pipelines/train.yaml. Trains from scratch (the CPU weights have another width). It has never
# been run, so its time and memory are unknown.
train:
  model:
    voxel: 0.3
    num_stages: 4
    init_dim: 64
    dense_dim: 256
    neighbor_limits: [57, 57, 57, 57]
    keypoint_k: 64
    keypoint_dilation: 2
    descriptor_dim: 256
    heads: 4
    layers: 3
    use_keypoints: true
    use_plane: true
  train_data: [data/train]
  val_data: [data/val]
  out: runs/gpu-full
  seed: 0
  steps: 200000
  lr: 0.0001
  lr_decay: 0.95
  lr_decay_every: 5000
  pair_max_distance: 10.0
  pair_min_overlap: 0.3
  crop_radius: null
  max_points: null
  positive_radius: 0.6  # as pipelines/train.yaml (docs/method.md)
  overlap_threshold: 0.3
  num_correspondences: 256
  checkpoint_every: 500
  transform_warmup_steps: 2000
  val_every: 2000
  val_pairs: 100
  device: cuda
