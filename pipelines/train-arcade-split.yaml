# `gmld train --config pipelines/train-arcade-split.yaml`: pipelines/train-balm-split.yaml on
# simulated scans: fine-tunes the shipped weights for 1,000 steps on the west of the held-out
# arcade world and validates on its east. Data (data/val-arcade from
# `gmld dataset sim --out data/val-arcade --split val-arcade --sensor os0_128 --length 600`):
#   A=data/val-arcade/arcade-131-os0_128/sim; G="--truth $A/ground_truth/ground_truth.parquet --y-min 40 --y-max 80"
#   gmld dataset logs $A/session_0.mcap $A/session_1.mcap $G --x-min -100 --x-max -60 --out data/arcade131-west
#   gmld dataset logs $A/session_0.mcap $A/session_1.mcap $G --x-min -58 --x-max -18 --out data/arcade131-east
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
  train_data: [data/arcade131-west]
  val_data: [data/arcade131-east]
  out: runs/arcade-split15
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
