# `gmld train --config pipelines/train-gpu.yaml`: the full-size model for one CUDA GPU.
# The paper's widths (backbone 64), neighbour limits at the 0.8 quantile measured on HDL-64E
# keyframes (54-57 across the stages; 57 for all), whole clouds (no crop, no point cap), the
# training worlds of the CPU run. Not run yet: no GPU has been lent to this project, so its
# time and memory are unmeasured; train from scratch (no init_from: the CPU weights are
# another width).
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
  positive_radius: 0.6  # the CPU configuration's measured choice (docs/model.md); was 2.4
  overlap_threshold: 0.3
  num_correspondences: 256
  checkpoint_every: 500
  transform_warmup_steps: 2000
  val_every: 2000
  val_pairs: 100
  device: cuda
