# `gmld merge LOG... -o OUT --config pipelines/merge.yaml`: every stage's options, with their
# defaults (written by tools/gen_merge_config.py). A section or key left out keeps its
# default; flags given on the command line win.
merge:
  ingest:
    points_topic: null  # PointCloud2 topic (default: auto).
    pose_topic: null  # Pose topic (default: auto).
    pose_frame: null  # Frame whose pose the pose topic gives (default: Odometry's child_frame_id; for PoseStamped/Path the sensor's).
    sensor_frame: null  # Sensor frame name for clouds published in the odometry frame (default: the pose frame, else 'sensor').
    pose_tolerance_s: 0.1  # A cloud without an exactly stamped pose is interpolated between the bracketing poses when both lie within this many seconds of its stamp.
    keyframe_distance: null  # Select keyframes from raw scans: a new one after moving this far (m).
    keyframe_angle: null  # ... or after turning this much (deg).
    pose_graph: null  # g2o file with the session's pose graph.
    sigma_translation: 0.05  # Default odometry edge sigma (m) when poses carry no covariance.
    sigma_rotation_deg: 0.5  # Default odometry edge sigma (deg) when poses carry no covariance.
    odometry: auto  # Where poses come from: auto (the pose topic; LiDAR odometry with KISS-ICP when the log has no pose source: no pose topic and no tf moving the clouds' frame), kiss-icp (LiDAR odometry, pose topics ignored) or none (a pose topic is required).
    lidar_odometry_min_scans: 10  # LiDAR odometry: fewest usable scans; a shorter log is refused.
    lidar_odometry_max_range: 100.0  # LiDAR odometry: points farther than this are left out (m).
    lidar_odometry_min_range: 0.0  # LiDAR odometry: points nearer than this are left out (m).
    lidar_odometry_voxel: null  # LiDAR odometry: KISS-ICP's map voxel (m; null: max range / 100, KISS-ICP's rule); scans are registered at 1.5 voxels.
    lidar_odometry_min_points: 100  # LiDAR odometry: fewest points a scan keeps after KISS-ICP's voxel filter; a scan with fewer is refused.
    lidar_odometry_min_overlap: 0.5  # LiDAR odometry: least share of a registered scan's points within one voxel of the previous scan (its correspondences); a scan with less is refused.
    lidar_odometry_max_acceleration: 10.0  # LiDAR odometry: largest acceleration taken for real motion (m/s^2). A scan registered farther from where the velocity of the scan before puts it than this acceleration explains (plus lidar_odometry_jump_margin) is refused.
    lidar_odometry_jump_margin: 0.3  # LiDAR odometry: registration noise allowed on top of that (m).
    lidar_odometry_max_angular_acceleration: 200.0  # LiDAR odometry: the same for turning: largest angular acceleration taken for real motion (deg/s^2).
    lidar_odometry_jump_margin_deg: 2.0  # LiDAR odometry: registration noise allowed in turning (deg).
    lidar_odometry_sigma_translation: 0.05  # Sigma of a LiDAR-odometry edge (m), every edge.
    lidar_odometry_sigma_rotation_deg: 0.5  # Sigma of a LiDAR-odometry edge (deg), every edge.
    batch_keyframes: 1  # Keyframes per Parquet row group (1: later stages read keyframes at random).
  describe:
    method: gmld  # Learned model or FPFH.
    model: null  # Weights file (default: the shipped weights).
    device: cpu  # auto, cpu, cuda or cuda:N.
    batch: 1  # Keyframes prepared (voxelised, neighbour pyramid built) ahead of the model by as many threads; 1: one at a time.
    workers: 1  # Processes describing keyframes at once on the CPU, each with its share of torch's threads (1: the stage's own process with all of them). Each worker loads its own copy of the model before its first keyframe.
    crop_radius: training  # Describe only the points within this distance of the sensor (m); training: the radius the weights were trained with (crop_radius in the weights' card; 40 m for the shipped ones); null: all points.
    yaw_average: 1  # Describe every keyframe at this many headings about its sensor and give each keypoint of the cloud as logged the mean of its descriptors over them (learned descriptors only; the stage then runs the model this many times a keyframe).
  candidates:
    method: gmld  # Descriptor method (gmld or fpfh).
    s: 256  # Smallest descriptor distances averaged.
    threshold: 0.5  # Inter-scan distance below which a pair can be a candidate.
    prefilter: scan_context  # scan_context: top_k by Scan Context ring keys of the clouds; global: top_k by pooled local descriptors; exhaustive: every pair.
    pooling: gem  # Global descriptor: mean, gem (sign-split GeM p=3) or mean_max.
    top_k: 10  # Keyframes retrieved per keyframe and direction.
    scan_context_select: true  # Also select, per keyframe, its retrieved pair of smallest Scan Context distance (below scan_context_threshold); false: the paper's rule alone.
    scan_context_threshold: 0.55  # Scan Context distance below which a pair can be selected by scan_context_select (`gmld calibrate` calibrates it on training worlds); verify checks every pair selected.
    intra_session: false  # Also pairs within each session.
    min_index_gap: 50  # Intra-session pairs: keyframe indices at least this far apart.
    batch_pairs: 8  # Keyframe pairs per batched matmul.
    block_keyframes: 256  # Keyframes per session held in memory at once (bfloat16).
    matmul_dtype: bfloat16  # Similarity matmul precision (results are exact either way).
    device: cpu  # torch device of the matmuls (cpu or cuda).
    threads: null  # Batches scored in parallel, each single-threaded on CPU (default: torch's thread count).
  verify:
    s: 256  # Keypoint correspondences: the s best descriptor pairs.
    correspondence_filter: clique  # clique: max clique of length-consistent pairs; none: plain SVD.
    consistency_tau: 1.0  # Length consistency tolerance |d_a - d_b| (m).
    clique_exact_limit: 100  # Max clique: exact search up to this many vertices after pruning.
    min_correspondences: 6  # Fewer consistent correspondences: rejected (svd).
    max_loaded_keyframes: 160  # Keyframes of a session pair held prepared at once (GICP clouds, descriptors); bounds memory, not results.
    yaw_hypotheses: 1  # Describe each keyframe at this many headings about its sensor and start GICP from the hypothesis whose clique is largest (the describe stage then describes every keyframe this many times).
    initial_guesses: [svd, scan_context]  # GICP starts tried in turn until one passes: svd (descriptor correspondences, the paper) and scan_context (the Scan Context yaw, no translation).
    registration: gmld  # Registration of each candidate: gmld (the starts of initial_guesses, then GICP and the checks below), kiss-matcher (KISS-Matcher's global registration of the two GICP clouds, no descriptors, as the start of the same GICP and checks), both (gmld first, then kiss-matcher for the candidates gmld does not accept).
    coarse_voxel: 1.0  # Voxel of the coarse GICP (m); null: no coarse stage.
    coarse_max_correspondence_distance: 2.0  # Coarse GICP correspondence distance (m).
    coarse_min_inlier_ratio: 0.7  # Share of coarse source points with a match below which a candidate is rejected before the fine GICP: it saves time, and the fine checks still decide.
    voxel: 0.3  # GICP downsampling voxel (m).
    covariance_neighbors: 20  # Neighbours per point covariance.
    max_correspondence_distance: 1.0  # GICP (m).
    max_iterations: 30  # GICP iterations.
    num_threads: 2  # small_gicp threads.
    max_distance: 5.0  # Farthest keyframes a loop closure may join (m, from the registration): the evaluation's revisit radius.
    min_inlier_ratio: 0.6  # Share of source points with a GICP match (calibrate).
    max_gicp_error: 0.35  # GICP error (0.5 r^T M r) per inlier (calibrate).
    pcm: true  # Run pairwise consistency maximisation.
    pcm_sigma_t: 0.02  # Odometry translation std per metre.
    pcm_sigma_r_deg: 0.02  # Odometry rotation std per metre (deg).
    pcm_floor_t: 0.2  # Std of every loop closure (m).
    pcm_floor_r_deg: 0.5  # Std of every loop closure (deg).
    pcm_use_gicp_covariance: true  # Add each loop closure's inverse GICP information to its floor.
    pcm_quantile: 0.99  # Chi-square quantile (6 dof).
    pcm_min_clique: 1  # Consistent sets smaller than this are no placement of a pair.
    pcm_hypotheses: 3  # Consistent sets kept per session pair, largest first: the placements the cross-session check (section consistency) chooses among.
  consistency:
    enabled: true  # Check loop closures across sessions (else every pair's largest consistent set is accepted as it is).
    hypotheses: 3  # Consistent sets (placements) kept per session pair.
    min_support: 2  # Loop closures a placement needs to be chosen.
    contest_support: 1  # Loop closures each of two disagreeing placements of one pair needs for the pair to count as contested (the world there repeats).
    ambiguity_ratio: 3.0  # A session is placed only when the loop closures that place it exceed those of its best competing placement this many times; else it is left unmerged as ambiguous.
    representatives: 4  # Loop closures of each placement tried in a cycle test.
    quantile: 0.99  # Chi-square quantile of cycle tests.
    max_search_steps: 20000  # Branch-and-bound steps of the joint selection.
  optimize:
    reference_session: null  # Session whose odometry frame becomes the map frame; null = the session in most loop closures (ties and no loop closures: the first session given).
    prior_sigma: 0.0001  # Sigma (m and rad) of the prior on the reference's first keyframe.
    robust: gnc  # gnc: graduated non-convexity with a truncated least squares loss on the loop closures (odometry and the prior known inliers); loop closures it weighs below min_weight are rejected (status back_end) and the graph is solved again without them. none: every loop closure is used.
    gnc_probability: 0.99  # A loop closure is an inlier while its whitened error is below the chi-square quantile of this probability (6 dof).
    min_weight: 0.5  # Loop closures the robust optimisation weighs below this are rejected.
    bend_t: 0.5  # Flag a session whose relative motion between two consecutive keyframes the merge changed by more than this (m).
    bend_r_deg: 2.0  # The same for the rotation (deg).
    loop_kernel: huber  # Robust kernel on loop-closure factors in the final solves.
    loop_kernel_width: 3.0  # Kernel width in whitened units (sigmas).
    scan_matching: true  # Add GICP scan-matching cost factors.
    scan_rounds: 2  # Overlap search + optimisation rounds with scan-matching factors.
    scan_overlap_min: 0.2  # Keyframe pairs overlapping at least this share.
    n_k: 5  # Best-overlapping partners kept per keyframe.
    scan_scale: 0.01  # Scale of the GICP cost (H, b, error).
    scan_voxel: 0.5  # Voxel of the scan-matching clouds (m).
    scan_covariance_neighbors: 20  # Neighbours per covariance.
    max_correspondence_distance: 1.0  # GICP correspondences at most this far (m).
    overlap_voxel: 1.0  # Voxel of the overlap clouds (m; used when above scan_voxel).
    overlap_distance: 1.0  # A point overlaps when the other cloud has a point this close (m); about overlap_voxel, since both clouds are sampled on that grid.
    overlap_radius: 30.0  # Overlap is computed for keyframes at most this far apart (m).
    overlap_candidates: 20  # Nearest other-session keyframes per keyframe whose overlap is computed.
    lm_max_iterations: 100  # Levenberg-Marquardt iterations.
    lm_relative_tolerance: 1.0e-05  # LM relative error decrease.
    num_threads: 2  # Threads for kd-tree searches and covariances (OpenMP); the stage runs alone, so as many as the machine's cores.
  output:
    map_voxel: 0.5  # Voxel of the merged map cloud (m).
    with_inputs: false  # Copy the input channels into merged.mcap.
  engine:
    name: local  # local: every stage in this process (describe.workers describes in parallel); ray: describe, candidates and verify on a Ray cluster (pip install 'gmld-logs[ray]'), consistency, optimize and export in this process.
    address: null  # Ray cluster to join: host:port of its head, ray://host:port (Ray Client) or auto (the cluster `ray start` runs on this machine); null: start a local cluster for this merge. Every node must see the work directory at the same path.
    cpus: null  # Local Ray cluster (address null): CPUs it uses (null: all).
    describe_actors: null  # Ray describe actors, each holding the model once and describing one session's keyframes at a time (null: as many as the cluster's CPUs, or GPUs with describe.device cuda, allow; at most one per session).
    describe_cpus: 1  # CPUs (torch threads) of each describe actor.
    describe_gpus: 1.0  # GPUs of each describe actor when describe.device is cuda.
    pairs_per_task: 8  # Most session pairs per Ray candidates or verify task (fewer when that would leave CPUs of the cluster idle).
    task_cpus: 1  # CPUs the Ray cluster reserves for each candidates or verify task.
