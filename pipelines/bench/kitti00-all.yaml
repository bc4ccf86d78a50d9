# The speed benchmark: every cloud of the KITTI 00-trajectory sessions as a keyframe (the
# simulator wrote one every 2 m): 513 + 511 + 382 + 578 = 1,984 keyframes, about 4 x 500, merged
# end to end (`tools/bench.py run kitti00-all`). Describe runs in two worker processes of one
# thread each (timings: docs/benchmarks.md).
merge:
  ingest:
    keyframe_distance: null
  describe:
    workers: 2
