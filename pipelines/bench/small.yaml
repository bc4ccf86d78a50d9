# Benchmark merges of the small simulated worlds (aliasing, disjoint): a keyframe every 6 m.
merge:
  ingest:
    keyframe_distance: 6.0
