# Preset for the classical stereo backend (models.stereo) on a CPU: the real-time CPU settings
# plus thresholds calibrated on simulated data for that backend's confidence scale
# (C = 1 + 9 w, Q = 10 w_tex; see docs/fusion.md, "Calibrating the thresholds").
inherit: fusion_realtime_cpu.yaml
thresholds:
  tau_i: 3.0     # τ_i: stereo confidences rarely exceed ~5 between neighbouring frames
  tau_c: 1.3     # τ_c
  tau_q: 2.0     # τ_q
keyframes:
  track_min_baseline: 0.04   # m: closer frames give the triangulating backend no parallax (C = 1)
  keyframe_scale: acoustic   # a new keyframe starts at s_m X_ff: no s_p chain (docs/fusion.md)
  free_space_margin: 0.03    # m: drop map points that keyframes saw through (docs/fusion.md)
  free_space_judges: all     # ... any other keyframe, nearer or not,
  free_space_votes: 2        # ... but two of them: one wrong keyframe cannot erase the map
  depth_edge_rel: 0.05       # drop map pixels 5 % off their neighbours 3 px away: flow skirts
  update_floor: 1.0          # C = 1 pixels (no depth, a filled-in value) do not move the average
graph:
  world_poses: arm           # the backend triangulates with the arm's poses: keep them (docs/fusion.md)
  sigma_dist: 0.03           # m: the distance residual on (10 leaves it out; docs/fusion.md)
refine:
  prior: 0.01                # 10x the default: a weaker tilt per keyframe (docs/fusion.md)
scale:
  refine_estimator: median   # s_p from the median distance ratio: least squares shrinks it (docs/fusion.md)
