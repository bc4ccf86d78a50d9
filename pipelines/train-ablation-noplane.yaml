# `gmld train --config pipelines/train-ablation-noplane.yaml --steps 250`: the paper's "without
# the plane embedding" ablation (use_plane: false: GeoTransformer's embeddings only), trained
# from scratch on four of the training worlds of pipelines/train.yaml with 2.4 m positive
# patches. Not shipped.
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
    use_plane: false
  train_data: [data/train/urban-1, data/train/urban-2, data/train/suburban-3, data/train/forest-4]
  val_data: [data/val]
  out: runs/ablation-noplane
  init_from: null
  seed: 0
  steps: 20000
  lr: 0.0003
  lr_decay: 0.95
  lr_decay_every: 1000
  pair_max_distance: 10.0
  pair_min_overlap: 0.3
  crop_radius: 40.0
  max_points: 12000
  positive_radius: 2.4
  overlap_threshold: 0.3
  num_correspondences: 256
  checkpoint_every: 50
  transform_warmup_steps: 2000
  val_every: 250
  val_pairs: 30
