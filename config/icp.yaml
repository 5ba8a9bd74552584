# ICP baseline settings, written by bench/tune_icp.py (best ADD AUC on the validation split).
threshold_frac: 0.05
iterations: 30
visible_only: true
estimator: generalized
schedule:
- 8.0
- 4.0
- 2.0
- 1.0
centroid_init: false
per_estimator:
  point_to_plane:
    threshold_frac: 0.05
    visible_only: true
    add_auc: 89.88
  generalized:
    threshold_frac: 0.1
    visible_only: true
    add_auc: 91.93
validation:
  objects: ycbv
  seed: 7
  frames: 15
  n_objects: 83
  init_add_auc: 81.65
  iterations_total: 30
  iterations_note: split across the schedule stages
  machine: Intel(R) Xeon(R) Processor (2 cores), torch 2 threads
sweep:
- estimator: point_to_plane
  visible_only: true
  threshold_frac: 0.02
  schedule:
  - 1.0
  centroid_init: false
  add_auc: 88.73
  ad_auc: 91.4
  adi_auc: 97.32
  ms_per_object: 207.5
  kept_init: 22
- estimator: point_to_plane
  visible_only: true
  threshold_frac: 0.02
  schedule:
  - 1.0
  centroid_init: true
  add_auc: 89.9
  ad_auc: 92.28
  adi_auc: 98.11
  ms_per_object: 272.33
  kept_init: 10
- estimator: point_to_plane
  visible_only: true
  threshold_frac: 0.02
  schedule:
  - 4.0
  - 2.0
  - 1.0
  centroid_init: false
  add_auc: 89.68
  ad_auc: 92.04
  adi_auc: 98.27
  ms_per_object: 475.2
  kept_init: 13
- estimator: point_to_plane
  visible_only: true
  threshold_frac: 0.02
  schedule:
  - 4.0
  - 2.0
  - 1.0
  centroid_init: true
  add_auc: 90.22
  ad_auc: 92.79
  adi_auc: 98.41
  ms_per_object: 415.35
  kept_init: 7
- estimator: point_to_plane
  visible_only: true
  threshold_frac: 0.02
  schedule:
  - 8.0
  - 4.0
  - 2.0
  - 1.0
  centroid_init: false
  add_auc: 89.94
  ad_auc: 92.29
  adi_auc: 98.49
  ms_per_object: 350.84
  kept_init: 8
- estimator: point_to_plane
  visible_only: true
  threshold_frac: 0.02
  schedule:
  - 8.0
  - 4.0
  - 2.0
  - 1.0
  centroid_init: true
  add_auc: 91.07
  ad_auc: 93.61
  adi_auc: 98.61
  ms_per_object: 315.33
  kept_init: 5
- estimator: point_to_plane
  visible_only: true
  threshold_frac: 0.05
  schedule:
  - 1.0
  centroid_init: false
  add_auc: 89.88
  ad_auc: 92.51
  adi_auc: 97.83
  ms_per_object: 182.86
  kept_init: 18
- estimator: point_to_plane
  visible_only: true
  threshold_frac: 0.05
  schedule:
  - 1.0
  centroid_init: true
  add_auc: 90.94
  ad_auc: 93.44
  adi_auc: 98.4
  ms_per_object: 247.18
  kept_init: 10
- estimator: point_to_plane
  visible_only: true
  threshold_frac: 0.05
  schedule:
  - 4.0
  - 2.0
  - 1.0
  centroid_init: false
  add_auc: 89.52
  ad_auc: 91.88
  adi_auc: 98.15
  ms_per_object: 207.0
  kept_init: 11
- estimator: point_to_plane
  visible_only: true
  threshold_frac: 0.05
  schedule:
  - 4.0
  - 2.0
  - 1.0
  centroid_init: true
  add_auc: 89.57
  ad_auc: 92.0
  adi_auc: 98.29
  ms_per_object: 260.3
  kept_init: 8
- estimator: point_to_plane
  visible_only: true
  threshold_frac: 0.05
  schedule:
  - 8.0
  - 4.0
  - 2.0
  - 1.0
  centroid_init: false
  add_auc: 88.31
  ad_auc: 90.8
  adi_auc: 98.21
  ms_per_object: 238.48
  kept_init: 8
- estimator: point_to_plane
  visible_only: true
  threshold_frac: 0.05
  schedule:
  - 8.0
  - 4.0
  - 2.0
  - 1.0
  centroid_init: true
  add_auc: 88.08
  ad_auc: 90.45
  adi_auc: 98.35
  ms_per_object: 264.02
  kept_init: 6
- estimator: point_to_plane
  visible_only: true
  threshold_frac: 0.1
  schedule:
  - 1.0
  centroid_init: false
  add_auc: 89.85
  ad_auc: 92.31
  adi_auc: 97.83
  ms_per_object: 123.33
  kept_init: 15
- estimator: point_to_plane
  visible_only: true
  threshold_frac: 0.1
  schedule:
  - 1.0
  centroid_init: true
  add_auc: 88.42
  ad_auc: 90.99
  adi_auc: 97.76
  ms_per_object: 156.81
  kept_init: 12
- estimator: point_to_plane
  visible_only: true
  threshold_frac: 0.1
  schedule:
  - 4.0
  - 2.0
  - 1.0
  centroid_init: false
  add_auc: 87.21
  ad_auc: 89.88
  adi_auc: 97.77
  ms_per_object: 177.3
  kept_init: 10
- estimator: point_to_plane
  visible_only: true
  threshold_frac: 0.1
  schedule:
  - 4.0
  - 2.0
  - 1.0
  centroid_init: true
  add_auc: 87.38
  ad_auc: 89.87
  adi_auc: 97.95
  ms_per_object: 186.59
  kept_init: 9
- estimator: point_to_plane
  visible_only: true
  threshold_frac: 0.1
  schedule:
  - 8.0
  - 4.0
  - 2.0
  - 1.0
  centroid_init: false
  add_auc: 84.1
  ad_auc: 87.96
  adi_auc: 97.72
  ms_per_object: 257.7
  kept_init: 10
- estimator: point_to_plane
  visible_only: true
  threshold_frac: 0.1
  schedule:
  - 8.0
  - 4.0
  - 2.0
  - 1.0
  centroid_init: true
  add_auc: 87.48
  ad_auc: 90.07
  adi_auc: 97.83
  ms_per_object: 235.84
  kept_init: 9
- estimator: generalized
  visible_only: true
  threshold_frac: 0.02
  schedule:
  - 1.0
  centroid_init: false
  add_auc: 87.34
  ad_auc: 90.46
  adi_auc: 96.96
  ms_per_object: 258.5
  kept_init: 15
- estimator: generalized
  visible_only: true
  threshold_frac: 0.02
  schedule:
  - 1.0
  centroid_init: true
  add_auc: 88.4
  ad_auc: 91.11
  adi_auc: 97.78
  ms_per_object: 249.85
  kept_init: 5
- estimator: generalized
  visible_only: true
  threshold_frac: 0.02
  schedule:
  - 4.0
  - 2.0
  - 1.0
  centroid_init: false
  add_auc: 89.61
  ad_auc: 92.02
  adi_auc: 98.22
  ms_per_object: 277.86
  kept_init: 5
- estimator: generalized
  visible_only: true
  threshold_frac: 0.02
  schedule:
  - 4.0
  - 2.0
  - 1.0
  centroid_init: true
  add_auc: 91.23
  ad_auc: 93.63
  adi_auc: 98.65
  ms_per_object: 312.6
  kept_init: 4
- estimator: generalized
  visible_only: true
  threshold_frac: 0.02
  schedule:
  - 8.0
  - 4.0
  - 2.0
  - 1.0
  centroid_init: false
  add_auc: 91.68
  ad_auc: 94.08
  adi_auc: 99.0
  ms_per_object: 399.1
  kept_init: 3
- estimator: generalized
  visible_only: true
  threshold_frac: 0.02
  schedule:
  - 8.0
  - 4.0
  - 2.0
  - 1.0
  centroid_init: true
  add_auc: 91.94
  ad_auc: 94.4
  adi_auc: 98.93
  ms_per_object: 357.56
  kept_init: 0
- estimator: generalized
  visible_only: true
  threshold_frac: 0.05
  schedule:
  - 1.0
  centroid_init: false
  add_auc: 90.37
  ad_auc: 92.93
  adi_auc: 98.26
  ms_per_object: 234.57
  kept_init: 13
- estimator: generalized
  visible_only: true
  threshold_frac: 0.05
  schedule:
  - 1.0
  centroid_init: true
  add_auc: 90.98
  ad_auc: 93.44
  adi_auc: 98.67
  ms_per_object: 243.25
  kept_init: 7
- estimator: generalized
  visible_only: true
  threshold_frac: 0.05
  schedule:
  - 4.0
  - 2.0
  - 1.0
  centroid_init: false
  add_auc: 92.34
  ad_auc: 94.83
  adi_auc: 99.09
  ms_per_object: 288.4
  kept_init: 4
- estimator: generalized
  visible_only: true
  threshold_frac: 0.05
  schedule:
  - 4.0
  - 2.0
  - 1.0
  centroid_init: true
  add_auc: 90.94
  ad_auc: 94.62
  adi_auc: 98.94
  ms_per_object: 340.93
  kept_init: 2
- estimator: generalized
  visible_only: true
  threshold_frac: 0.05
  schedule:
  - 8.0
  - 4.0
  - 2.0
  - 1.0
  centroid_init: false
  add_auc: 92.42
  ad_auc: 94.9
  adi_auc: 99.1
  ms_per_object: 346.76
  kept_init: 2
- estimator: generalized
  visible_only: true
  threshold_frac: 0.05
  schedule:
  - 8.0
  - 4.0
  - 2.0
  - 1.0
  centroid_init: true
  add_auc: 90.41
  ad_auc: 94.14
  adi_auc: 98.87
  ms_per_object: 328.57
  kept_init: 1
- estimator: generalized
  visible_only: true
  threshold_frac: 0.1
  schedule:
  - 1.0
  centroid_init: false
  add_auc: 91.93
  ad_auc: 94.4
  adi_auc: 98.75
  ms_per_object: 188.59
  kept_init: 8
- estimator: generalized
  visible_only: true
  threshold_frac: 0.1
  schedule:
  - 1.0
  centroid_init: true
  add_auc: 91.97
  ad_auc: 94.5
  adi_auc: 98.81
  ms_per_object: 198.22
  kept_init: 7
- estimator: generalized
  visible_only: true
  threshold_frac: 0.1
  schedule:
  - 4.0
  - 2.0
  - 1.0
  centroid_init: false
  add_auc: 92.25
  ad_auc: 94.83
  adi_auc: 99.04
  ms_per_object: 418.46
  kept_init: 2
- estimator: generalized
  visible_only: true
  threshold_frac: 0.1
  schedule:
  - 4.0
  - 2.0
  - 1.0
  centroid_init: true
  add_auc: 91.13
  ad_auc: 93.72
  adi_auc: 98.7
  ms_per_object: 394.56
  kept_init: 1
- estimator: generalized
  visible_only: true
  threshold_frac: 0.1
  schedule:
  - 8.0
  - 4.0
  - 2.0
  - 1.0
  centroid_init: false
  add_auc: 91.99
  ad_auc: 94.53
  adi_auc: 99.05
  ms_per_object: 453.2
  kept_init: 1
- estimator: generalized
  visible_only: true
  threshold_frac: 0.1
  schedule:
  - 8.0
  - 4.0
  - 2.0
  - 1.0
  centroid_init: true
  add_auc: 91.09
  ad_auc: 93.71
  adi_auc: 98.7
  ms_per_object: 481.41
  kept_init: 1
