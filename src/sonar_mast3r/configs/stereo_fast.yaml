# Classical stereo backend, faster variant (DIS fast) for slow CPUs; see docs/stereo.md.
# Pixel quantities are in full-resolution pixels of the preprocessed (rectified) image.
flow_preset: fast            # DIS preset: fast (~10 ms less per pair on one core, ~2x depth error)
flow_scale: 0.5            # flow and geometry at half resolution, resized back to the image
flow_min_width: 256        # ... but at least 256 px wide (or the image's width)
flow_upsample_width: null  # no upsampling of narrow images (2x flow cost in stereo.yaml)
flow_max_upscale: 2.0      # (unused without flow_upsample_width)
flow_smoothness: null      # DIS fast's own variational smoothness (the 5 of stereo.yaml is measured with medium only)
flow_prior_depth: 0.6      # [m] plane whose homography pre-warps image j before flow (null: rotation only)
flow_normalize: true       # stretch 1-99 percentile to 0..255 before flow
desc_scales:               # descriptor scales [Gaussian sigma px, tap spacing px]; d = 8 per scale
  - [1.0, 1]
  - [2.0, 2]
  - [4.0, 4]
flow_sigma: 0.3            # flow error [px] of a consistent match
rel_depth_ref: 0.02        # predicted relative depth error at precision weight 1/2
sigma_fb: 2.0              # forward-backward flow error [px] at outlier gate exp(-1)
sigma_reproj: 2.0          # reprojection (epipolar) error [px] at outlier gate exp(-1)
texture_ref: 0.002         # texture strength [gray levels/px] at weight 1/2
texture_window: 2.0        # structure tensor window sigma [px]
c_gain: 9.0                # C = 1 + c_gain * w  (C in [1, 10])
q_max: 10.0                # Q = q_max * w_tex  (Q in [0, 10])
min_depth: 0.02            # [m] valid triangulated depth range
max_depth: 10.0
fallback_depth: 1.0        # [m] depth given to pixels without a valid triangulation (C = 1)
min_baseline: 0.0001       # [m] baselines below count as zero: no depth, C = 1
