# Benchmark merges of the KITTI 00-trajectory sessions: a keyframe every 12 m (fits the time).
merge:
  ingest:
    keyframe_distance: 12.0
