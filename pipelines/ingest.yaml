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
  odometry: auto            # auto: the pose topic, else (no pose topic, no tf moving the sensor) KISS-ICP LiDAR odometry; kiss-icp: always; none: a pose topic is required
  lidar_odometry_min_scans: 10             # LiDAR odometry refuses a log with fewer usable scans
  lidar_odometry_max_range: 100.0          # KISS-ICP: points farther than this are left out (m)
  lidar_odometry_min_range: 0.0            # KISS-ICP: points nearer than this are left out (m)
  lidar_odometry_voxel: null               # KISS-ICP map voxel (m); null = max range / 100
  lidar_odometry_min_points: 100           # refuse a scan with fewer points after KISS-ICP's voxel filter
  lidar_odometry_min_overlap: 0.5          # refuse a scan with a smaller share of points within one voxel of the previous scan
  lidar_odometry_max_acceleration: 10.0    # refuse a scan registered farther from the constant-velocity prediction than this acceleration explains (m/s^2) ...
  lidar_odometry_jump_margin: 0.3          # ... plus this registration noise (m)
  lidar_odometry_max_angular_acceleration: 200.0  # the same for turning (deg/s^2) ...
  lidar_odometry_jump_margin_deg: 2.0      # ... plus this (deg)
  lidar_odometry_sigma_translation: 0.05   # sigma of every LiDAR-odometry edge (m)
  lidar_odometry_sigma_rotation_deg: 0.5   # sigma of every LiDAR-odometry edge (deg)
