# The speed benchmark of issue 5: the KITTI 00-trajectory sessions with a keyframe every 2 m,
# about 4 x 500 keyframes, merged end to end (`tools/bench.py run kitti00-2m`).
merge:
  ingest:
    keyframe_distance: 2.0
