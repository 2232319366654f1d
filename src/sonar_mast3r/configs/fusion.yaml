# Sonar-MASt3R fusion defaults (sonar_mast3r.fusion.config.FusionConfig). Symbols: the paper's.
# Spec defaults: spec-mast3r-slam.md §10.1; calibration of τ_*: docs/fusion.md.
thresholds:
  tau_i: 6.0     # τ_i  init: first frame with max(C_ii) > τ_i becomes keyframe 0
  tau_c: 1.5     # τ_c  Ω_M': pointmap confidences C_k, C_f > τ_c (MASt3R-SLAM: 0)
  tau_q: 2.0     # τ_q  Ω_M': match confidence sqrt(Q_f Q_k) > τ_q (MASt3R-SLAM: 1.5)
  tau_k: 0.333   # τ_k  new keyframe when min(α_match, α_unique) < τ_k
  tau_r: 0.05    # τ_r  recovery mode when α_match < τ_r (< τ_k)
  tau_f: 0.1     # τ_f  factor-graph edge when the match fraction > τ_f
scale:
  ransac_rel_thresh: 0.05
  ransac_iterations: 128
  min_pixels: 100
  min_inlier_ratio: 0.2
  refine_mode: pointmap
  min_matches: 50
  sp_range: [0.5, 2.0]
matching:
  max_iter: 10
  lambda_init: 1.0e-8
  convergence_thresh: 1.0e-6
  dist_thresh: 0.05      # metres (matching runs on s_m-scaled pointmaps)
  radius: 3
  dilation_max: 5
  query_stride: 2
graph:
  max_iters: 10
  sigma_ray: 0.003
  sigma_dist: 10.0
  huber: 1.345
  edge_candidates: 3
  candidate_max_distance: 0.5
  candidate_max_angle_deg: 60.0
  align_with_scale: true     # X as Sim(3): the arm fixes what is left of the acoustic scale bias
  align_min_extent: 0.1      # m: shorter components borrow the scale of the longer ones
keyframes:
  filtering_mode: weighted_pointmap
  export_conf: 1.5
  recovery_window: 10
  color_correction: equalize
rectify:
  width: 512
  height: 384
  balance: 0.0
  fov_scale: 1.0
