# ICP baseline settings, written by bench/tune_icp.py (best ADD AUC on the validation split).
threshold_frac: 0.05
iterations: 30
visible_only: true
estimator: generalized
per_estimator:
  point_to_plane:
    threshold_frac: 0.02
    visible_only: true
    add_auc: 88.7
  generalized:
    threshold_frac: 0.05
    visible_only: true
    add_auc: 91.19
validation:
  objects: ycbv
  seed: 7
  frames: 15
  n_objects: 88
  init_add_auc: 82.13
  machine: Intel(R) Xeon(R) Processor (2 cores), torch 2 threads
sweep:
- estimator: point_to_plane
  visible_only: true
  threshold_frac: 0.02
  add_auc: 88.7
  ad_auc: 91.36
  adi_auc: 97.34
  ms_per_object: 122.8
- estimator: point_to_plane
  visible_only: true
  threshold_frac: 0.05
  add_auc: 88.64
  ad_auc: 91.67
  adi_auc: 97.8
  ms_per_object: 105.7
- estimator: point_to_plane
  visible_only: true
  threshold_frac: 0.1
  add_auc: 86.57
  ad_auc: 91.02
  adi_auc: 97.88
  ms_per_object: 180.1
- estimator: point_to_plane
  visible_only: true
  threshold_frac: 0.15
  add_auc: 86.81
  ad_auc: 91.14
  adi_auc: 97.35
  ms_per_object: 195.13
- estimator: point_to_plane
  visible_only: true
  threshold_frac: 0.2
  add_auc: 88.06
  ad_auc: 91.36
  adi_auc: 97.44
  ms_per_object: 169.04
- estimator: point_to_plane
  visible_only: true
  threshold_frac: 0.3
  add_auc: 87.48
  ad_auc: 90.7
  adi_auc: 97.1
  ms_per_object: 103.45
- estimator: point_to_plane
  visible_only: true
  threshold_frac: 0.5
  add_auc: 86.39
  ad_auc: 90.64
  adi_auc: 96.97
  ms_per_object: 86.58
- estimator: point_to_plane
  visible_only: false
  threshold_frac: 0.02
  add_auc: 87.77
  ad_auc: 90.59
  adi_auc: 97.03
  ms_per_object: 145.59
- estimator: point_to_plane
  visible_only: false
  threshold_frac: 0.05
  add_auc: 86.96
  ad_auc: 89.97
  adi_auc: 96.85
  ms_per_object: 180.18
- estimator: point_to_plane
  visible_only: false
  threshold_frac: 0.1
  add_auc: 80.85
  ad_auc: 87.83
  adi_auc: 96.01
  ms_per_object: 223.89
- estimator: point_to_plane
  visible_only: false
  threshold_frac: 0.15
  add_auc: 79.49
  ad_auc: 83.38
  adi_auc: 94.53
  ms_per_object: 145.82
- estimator: point_to_plane
  visible_only: false
  threshold_frac: 0.2
  add_auc: 81.16
  ad_auc: 83.53
  adi_auc: 93.51
  ms_per_object: 145.94
- estimator: point_to_plane
  visible_only: false
  threshold_frac: 0.3
  add_auc: 75.53
  ad_auc: 80.89
  adi_auc: 92.67
  ms_per_object: 236.22
- estimator: point_to_plane
  visible_only: false
  threshold_frac: 0.5
  add_auc: 75.99
  ad_auc: 81.53
  adi_auc: 92.71
  ms_per_object: 202.01
- estimator: generalized
  visible_only: true
  threshold_frac: 0.02
  add_auc: 87.79
  ad_auc: 90.54
  adi_auc: 96.7
  ms_per_object: 255.88
- estimator: generalized
  visible_only: true
  threshold_frac: 0.05
  add_auc: 91.19
  ad_auc: 93.85
  adi_auc: 98.21
  ms_per_object: 336.58
- estimator: generalized
  visible_only: true
  threshold_frac: 0.1
  add_auc: 90.3
  ad_auc: 92.9
  adi_auc: 98.41
  ms_per_object: 431.23
- estimator: generalized
  visible_only: true
  threshold_frac: 0.15
  add_auc: 90.59
  ad_auc: 93.27
  adi_auc: 98.46
  ms_per_object: 501.22
- estimator: generalized
  visible_only: true
  threshold_frac: 0.2
  add_auc: 89.8
  ad_auc: 92.5
  adi_auc: 98.44
  ms_per_object: 309.56
- estimator: generalized
  visible_only: true
  threshold_frac: 0.3
  add_auc: 89.83
  ad_auc: 92.47
  adi_auc: 98.55
  ms_per_object: 400.17
- estimator: generalized
  visible_only: true
  threshold_frac: 0.5
  add_auc: 90.11
  ad_auc: 92.74
  adi_auc: 98.7
  ms_per_object: 300.72
- estimator: generalized
  visible_only: false
  threshold_frac: 0.02
  add_auc: 87.7
  ad_auc: 90.77
  adi_auc: 96.86
  ms_per_object: 384.68
- estimator: generalized
  visible_only: false
  threshold_frac: 0.05
  add_auc: 89.15
  ad_auc: 91.98
  adi_auc: 97.53
  ms_per_object: 425.32
- estimator: generalized
  visible_only: false
  threshold_frac: 0.1
  add_auc: 88.56
  ad_auc: 92.91
  adi_auc: 97.91
  ms_per_object: 267.01
- estimator: generalized
  visible_only: false
  threshold_frac: 0.15
  add_auc: 88.78
  ad_auc: 91.67
  adi_auc: 97.47
  ms_per_object: 325.01
- estimator: generalized
  visible_only: false
  threshold_frac: 0.2
  add_auc: 86.67
  ad_auc: 89.5
  adi_auc: 95.67
  ms_per_object: 323.05
- estimator: generalized
  visible_only: false
  threshold_frac: 0.3
  add_auc: 82.14
  ad_auc: 85.26
  adi_auc: 94.98
  ms_per_object: 372.06
- estimator: generalized
  visible_only: false
  threshold_frac: 0.5
  add_auc: 82.43
  ad_auc: 86.25
  adi_auc: 94.9
  ms_per_object: 368.82
