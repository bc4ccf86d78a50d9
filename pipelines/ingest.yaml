# Options of `gmld ingest --config pipelines/ingest.yaml`. Every key is also a command-line flag
# (underscores become dashes); a flag given on the command line wins over this file.
ingest:
  points_topic: null        # PointCloud2 topic; null = the PointCloud2 topic with most messages
  pose_topic: null          # Odometry / PoseStamped / PoseWithCovarianceStamped / Path topic; null = auto
  pose_frame: null          # frame whose pose the pose topic gives; null = Odometry's child frame, else the sensor's
  sensor_frame: null        # sensor frame name for clouds published in the odometry frame
  pose_tolerance_s: 0.1     # interpolate between bracketing poses within this many seconds of the cloud stamp
  keyframe_distance: null   # raw scans: keep a keyframe after moving this far (m)
  keyframe_angle: null      # ... or after turning this much (deg)
  pose_graph: null          # g2o file with the session's pose graph (one log only)
  sigma_translation: 0.05   # default odometry edge sigma (m) when poses carry no covariance
  sigma_rotation_deg: 0.5   # default odometry edge sigma (deg)
  batch_keyframes: 1        # keyframes per Parquet row group (later stages read single keyframes)
