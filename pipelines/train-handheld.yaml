# `gmld train --config pipelines/train-handheld.yaml`: fine-tunes the shipped weights for 750
# steps on the HDL-64E training worlds plus two `arcade` worlds scanned by a hand-held sensor:
# 64 beams over a 90 deg field (os0_64), physically tilted a median 10 deg per keyframe; roll and
# pitch augmentation of up to 10 deg. Data:
#   gmld dataset sim --out data/train
#   gmld dataset sim --out data/train-handheld --split train-arcade \
#     --sensor os0_64 --sensor-tilt 10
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
  out: runs/cpu-t17
  init_from: gmld_logs/weights/gmld-cpu.pt   # continue from the shipped weights
  seed: 17
  steps: 750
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
