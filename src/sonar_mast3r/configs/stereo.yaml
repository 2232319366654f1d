# Classical stereo backend (sonar_mast3r.models.stereo.StereoConfig); see docs/stereo.md.
# Pixel quantities are in full-resolution pixels of the preprocessed (rectified) image.
flow_preset: medium          # DIS optical flow preset: ultrafast | fast | medium
flow_scale: 0.5            # flow and geometry at half resolution, resized back to the image
flow_min_width: 256        # ... but at least 256 px wide (or the image's width)
flow_upsample_width: 512   # narrower images are upsampled towards 512 px for the flow
flow_max_upscale: 2.0      # ... by at most 2x
flow_finest_scale: null    # DIS finest pyramid level (0: full flow resolution; null: the preset's, 1)
flow_smoothness: 5.0       # DIS variational refinement alpha (null: the preset's, 20); lower = sharper edges
flow_prior_depth: 0.6      # [m] plane whose homography pre-warps image j before flow (null: rotation only)
flow_normalize: true       # stretch 1-99 percentile to 0..255 before flow
haze_sigma: null           # [px] local contrast normalisation window for hazy images (null: off; stereo_turbid: 8)
haze_texture: [0.006, 0.012]  # median local deviation: full normalisation at or below, none at or above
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
