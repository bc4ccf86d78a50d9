# `gmld train --config pipelines/train-arcade-split.yaml`: the simulated control of session 15's
# BALM split runs (pipelines/train-balm-split*.yaml). Fine-tuned on 77 real scans of the north of
# the BALM courtyard, the shipped weights learnt the training pairs (descriptor precision there
# 0.08 -> 0.36) but not the held-out south (0.165 -> 0.174). Does the same happen with about as
# few simulated scans? Data: two regions of the held-out arcade world (docs/simulator.md),
#   A=data/val-arcade/arcade-131-os0_128/sim; G="--truth $A/ground_truth/ground_truth.parquet --y-min 40 --y-max 80"
#   python tools/make_log_training_data.py $A/session_0.mcap $A/session_1.mcap $G --x-min -100 --x-max -60 --out data/arcade131-west
#   python tools/make_log_training_data.py $A/session_0.mcap $A/session_1.mcap $G --x-min -58 --x-max -18 --out data/arcade131-east
# (80 and 45 keyframes; python tools/region_overlap.py data/arcade131-west data/arcade131-east:
# a median 65.5 % of an eastern scan's voxels were seen from the west, against 88.6 % in BALM).
# The rule, written before the first step, is the BALM runs': the fine-tune generalises if the
# uniform average of the validated steps (250-1,000, runs/arcade-split15/validated/) gets an SVD
# recall at least 10 points above the shipped file's and an inlier ratio at least 2 points above
# it, both on the same 30 eastern pairs of
#   python tools/eval_registration.py --max-pairs 30 --methods gmld --sim data/arcade131-east --balm none
# Otherwise the settings of the BALM runs (seed 15, 2 threads, 1,000 steps).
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
