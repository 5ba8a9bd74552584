# Settings of every refinement backend: the one place the node (refiner.backend_config), `spore replay`,
# `spore eval`, `spore demo` and bench/ read them from. Field meanings: spore_core/icp/settings.py IcpSettings
# and spore_core/agent/refine_params.py RefineParams (+ weights). A key a backend does not have is an error.
spore_icp:  # the learned policy, then a short generalized-ICP polish, competing with an ICP from the initial poses
  weights: ""  # "" = the shipped spore_core/agent/weights/spore_default.safetensors
  iterations: 10
  decoding: expected
  use_scoring: true
  use_plausibility_channel: true
  polish_icp: true
  polish_iterations: 12  # split over the stages (bench/refine.py --seed 7: as accurate as 20 beside the ICP from the inits)
  polish_schedule: [2.0, 1.0]  # x 0.05 model diameter, coarse to fine
  polish_select: true
  polish_max_source_points: 1024  # visible-source points per object
  polish_render_stride: 2  # the visible source is ray-cast at every 2nd pixel
  polish_voxel_m: 0.004  # target and source voxels of the polish (the baseline's 2.5 mm costs 1.5x; bench/tune_polish.py)
  polish_outlier_nb: 20  # outlier removal of the target, shared with the ICP from the inits (thin objects)
  polish_source_normals: render  # the hit triangles' normals: no neighbour search per stage
  init_icp_schedule: [8.0, 4.0, 2.0, 1.0]  # an ICP from the initial poses (bench/refine.py --tail detector)
  init_icp_iterations: 12
  init_icp_max_turn_deg: 10.0  # it competes only where it turned its start by at most this (gross inits: the policy's)
  init_icp_tolerance: 0.005  # where it competes it wins a tie: it may score this much lower than the policy's pose (bench/refine.py --tail detector --seed 7, 8)
  init_margin: 0.1  # a refined pose replaces the initial one only when it scores this much higher (bench/refine.py --tail detector --seed 7)
spore:  # the learned policy alone
  weights: ""
  iterations: 10
  decoding: expected
  use_scoring: true
  use_plausibility_channel: true
  polish_icp: false
icp:  # tuned by bench/tune_icp.py (seed 7, 15 frames: ADD AUC 92.42; sweep in bench/results/tune_icp.json)
  estimator: generalized
  threshold_frac: 0.05  # x model diameter, the finest stage
  schedule: [8.0, 4.0, 2.0, 1.0]
  iterations: 30  # split across the schedule stages
  visible_only: true
  centroid_init: false
icp_p2pl:  # the paper's P2Pl-ICP row: best single-threshold point-to-plane of the same sweep (ADD AUC 89.88)
  estimator: point_to_plane
  threshold_frac: 0.05
  schedule: [1.0]
  iterations: 30
  visible_only: true
  centroid_init: false
icp_c2f:  # the plain coarse-to-fine point-to-plane ICP a user writes first: Open3D, 4 -> 2 -> 1 cm, 30 iterations each
  estimator: point_to_plane
  thresholds_m: [0.04, 0.02, 0.01]
  iterations: 90
  visible_only: true
  centroid_init: false
init: {}  # pass-through
