# Parameters of the spore refiner node, at their defaults: written by python -m spore_ros.tools.reference_docs from
# the parameter table (spore_ros/param_specs.py, which holds their descriptions; `ros2 param describe` shows them).
# The node loads this file from its share directory unless another --params-file is given; `-p name:=value`
# overrides either. "dynamic": a running node takes a change (ros2 param set) from its next frame on.
/**:
  ros__parameters:
    objects:
      registry: "ycbv"
    refiner:
      backend: "spore_icp"  # "spore_icp" | "spore" | "icp" | "icp_p2pl" | "icp_c2f" | "init"
      backend_config: "config/backends.yaml"
      hypotheses: 1  # [1, 16]
      device: "cpu"
      weights: ""
      worker: "process"  # "process" | "thread"
      worker_nice: 10  # [0, 19]
      worker_threads: 0  # [-1, 256]
      frame_timeout_s: 30.0  # [0.0, 86400.0], dynamic
    inputs:
      objects: "initial_poses"  # "initial_poses" | "detections"
    sync:
      queue_s: 1.0  # [0.0, 60.0]
      queue_max_messages: 50  # [1, 1000]
      slop_s: 0.0  # [0.0, 10.0], dynamic
      reset_backwards_s: 1.0  # [0.0, 86400.0]
      max_future_s: 1.0  # [0.0, 86400.0]
      max_input_age_s: 5.0  # [0.0, 86400.0], dynamic
      camera_info: "latest"  # "latest" | "stamp"
    limits:
      max_pixels: 2304000  # [1, 1073741824], dynamic
      min_mask_pixels: 50  # [0, 16777216], dynamic
      max_objects: 64  # [1, 4096], dynamic
      min_init_in_mask: 0.1  # [0.0, 1.0], dynamic
    watchdog:
      timeout_s: 3.0  # [0.1, 3600.0]
    diagnostics:
      period_s: 1.0  # [0.05, 60.0]
    outputs:
      marker_mode: "mesh"  # "mesh" | "points" | "none", dynamic
      plane: true  # dynamic
      tf: "refined"  # "refined" | "plausible" | "none", dynamic
      qos_depth: 5  # [1, 1000]
    tracking:
      enabled: false
      backend: ""  # "" | "spore_icp" | "spore" | "icp" | "icp_p2pl" | "icp_c2f" | "init"
      iterations: 0  # [-1, 1000]
      polish_iterations: 4  # [0, 1000]
      mask_dilation_px: 3  # [0, 100], dynamic
      mask_depth_gate_m: 0.03  # [0.001, 10.0], dynamic
      min_score: 0.35  # [0.0, 1.0], dynamic
      max_step_m: 0.04  # [0.001, 10.0], dynamic
      max_step_deg: 25.0  # [0.1, 180.0], dynamic
      lost_statuses: "intersecting"  # dynamic
      lost_after: 2  # [1, 1000], dynamic
      lost_timeout_s: 10.0  # [0.0, 86400.0], dynamic
      sync_wait_s: 0.1  # [0.0, 10.0]
    qos:
      depth:
        reliability: "auto"  # "auto" | "reliable" | "best_effort"
        depth: 5  # [1, 1000]
      camera_info:
        reliability: "auto"  # "auto" | "reliable" | "best_effort"
        depth: 5  # [1, 1000]
      masks:
        reliability: "auto"  # "auto" | "reliable" | "best_effort"
        depth: 5  # [1, 1000]
      initial_poses:
        reliability: "auto"  # "auto" | "reliable" | "best_effort"
        depth: 5  # [1, 1000]
      detections:
        reliability: "auto"  # "auto" | "reliable" | "best_effort"
        depth: 5  # [1, 1000]
