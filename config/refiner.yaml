# Parameters of the spore refiner node; spore_ros/params.py holds their descriptions and ranges
# (`ros2 param describe` shows them). The node loads this file from its share directory unless another
# --params-file is given; `-p name:=value` overrides either.
/**:
  ros__parameters:
    objects:
      registry: "ycbv"
    refiner:
      backend: "spore_icp"  # spore_icp | spore | icp | icp_p2pl | init
      backend_config: "config/backends.yaml"  # settings of every backend
      hypotheses: 1  # [1, 16], starting poses per object (1 = the initial pose; 4 adds flips / quarter turns)
      device: "cpu"
      weights: ""
      worker: "process"  # process | thread
      worker_nice: 10  # [0, 19]
      worker_threads: 0  # [0, 256], 0 = the libraries' defaults
      frame_timeout_s: 30.0  # [0.0, 86400.0], per-frame budget (0 = none): the worker process is killed past it
    sync:
      queue_size: 5  # [1, 100]
      slop_s: 0.05  # [0.0, 10.0]
      reset_backwards_s: 1.0  # [0.0, 86400.0]
      max_input_age_s: 5.0  # [0.0, 86400.0], inputs older on arrival are dropped (0 = off: bags without sim time)
      camera_info: "latest"  # latest (newest per frame_id) | stamp (matched by stamp)
    limits:
      max_pixels: 2304000  # [1, 1073741824], 1920 x 1200
      min_mask_pixels: 50  # [0, 16777216]
      max_objects: 64  # [1, 4096]
      min_init_in_mask: 0.1  # [0.0, 1.0]
    watchdog:
      timeout_s: 3.0  # [0.1, 3600.0]
    diagnostics:
      period_s: 1.0  # [0.05, 60.0]
    outputs:
      marker_mode: "mesh"  # mesh | points | none
      plane: true
      qos_depth: 5  # [1, 1000]
    tracking:  # docs/ros_interface.md "Tracking"
      enabled: false
      backend: ""  # "" = refiner.backend, or a backend name (the one of frames without detections)
      iterations: 0  # [-1, 1000], policy steps of spore / spore_icp between detections (0 = the polish alone), icp's iterations; -1 = its own
      polish_iterations: 4  # [0, 1000], spore_icp's ICP polish iterations between detections (finest stage); 0 = its own
      mask_dilation_px: 3  # [0, 100]
      mask_depth_gate_m: 0.03  # [0.001, 10.0]
      min_score: 0.35  # [0.0, 1.0]
      max_step_m: 0.04  # [0.001, 10.0]
      max_step_deg: 25.0  # [0.1, 180.0]
      lost_statuses: "intersecting"  # comma-separated: intersecting, floating, unstable ("" = none)
      lost_after: 2  # [1, 1000]
      lost_timeout_s: 10.0  # [0.0, 86400.0], a lost object is forgotten after this long; 0 = never
      sync_wait_s: 0.1  # [0.0, 10.0]
    qos:
      depth:
        reliability: "auto"  # auto (what the publishers offer) | best_effort (REP 2003 sensor data) | reliable
        depth: 5  # [1, 1000]
      camera_info:
        reliability: "auto"  # auto (what the publishers offer) | best_effort (REP 2003 sensor data) | reliable
        depth: 5  # [1, 1000]
      masks:
        reliability: "auto"  # auto (what the publishers offer) | best_effort (REP 2003 sensor data) | reliable
        depth: 5  # [1, 1000]
      initial_poses:
        reliability: "auto"  # auto (what the publishers offer) | best_effort (REP 2003 sensor data) | reliable
        depth: 5  # [1, 1000]
      detections:
        reliability: "auto"  # auto (what the publishers offer) | best_effort (REP 2003 sensor data) | reliable
        depth: 5  # [1, 1000]
