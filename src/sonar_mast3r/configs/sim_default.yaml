# Simulator defaults (docs/spec-simulator.md section 9). Every assumption is a key.
# Angles in degrees, lengths in metres. Load with sonar_mast3r.sim.load_config(path).
name: sim
seed: 0
camera_frames: null
sonar_frames: null
water:
  ntu: 0.5
  kappa_b: 1.2
  gamma: 0.5
  bstar_p: 0.5
  astar_nap443: 0.04
  s_nap: 0.0123
  a_w:
  - 0.26
  - 0.043
  - 0.01
  hg_g: 0.92
  bb_ratio: 0.018
optics:
  bands_nm:
  - 610.0
  - 530.0
  - 460.0
  eta: 0.6
  theta_fs: 0.05
  fs_slabs_m:
  - 0.35
  - 0.6
  - 1.0
  backscatter_lut_grid:
  - 64
  - 48
  backscatter_lut_ranges: 128
lamp:
  offsets_m:
  - - -0.12
    - 0.0
    - 0.0
  - - 0.12
    - 0.0
    - 0.0
  beam_exponent: 2.0
  rgb:
  - 0.8
  - 0.95
  - 1.0
ambient:
  level: 0.05
  mu0: 1.0
camera:
  preset: fisheye140
  native_width: 1600
  native_height: 1200
  width: 512
  height: 384
  vignetting_exp: 1.5
  gamma_srgb: true
  sensor:
    full_well: 10000.0
    read_noise: 3.0
    prnu: 0.01
    adc_bits: 10
    jpeg_quality: 85
    awb_clamp: 0.15
    ref_electrons: 5000.0
  exposure:
    target: 0.05
    t_min_ms: 0.1
    t_max_ms: 30.0
    gain_max: 16.0
    adapt: 0.5
  motion_blur_subframes: 1
  exposure_time_s: 0.03
  turbid_gaps: []
sonar:
  freq_hz: 1200000.0
  sound_speed: 1482.0
  n_beams: 512
  n_ranges: 398
  hfov_deg: 130.0
  vfov_deg: 20.0
  min_range_m: 0.1
  max_range_m: 2.0
  el_rays: 64
  el_span_deg: 30.0
  az_subrays: 2
  az_beamwidth_deg: 0.6
  sidelobe_db: -25.0
  sidelobe_span_deg: 10.0
  range_psf_bins: 0.6
  cos_exponent: 1.0
  splat: 4
  absorption_db_m: 0.32
  gain: 10.0
  gamma: 0.5
  floor_level_at_1m: 60.0
  nearfield_amp: 0.0005
  nearfield_r0: 0.03
  nearfield_decay_m: 0.02
  noise:
    add_sigma: 0.08
    mult_sigma: 0.0
    k_nu_floor: 4.0
    k_nu_object: 20.0
rig:
  T_wrist_cam:
    xyz:
    - 0.05
    - 0.08
    - 0.0
    rpy_deg:
    - 0.0
    - 60.0
    - 0.0
  T_wrist_sonar:
    xyz:
    - 0.1
    - 0.0
    - -0.05
    rpy_deg:
    - 0.0
    - 0.0
    - 0.0
  calib_perturb_pos_m: 0.002
  calib_perturb_rot_deg: 0.3
pose_noise:
  enabled: true
  white_pos_m: 0.0015
  white_rot_deg: 0.1
  ou_pos_m: 0.004
  ou_rot_deg: 0.25
  ou_tau_s: 5.0
timing:
  cam_latency_s: 0.06
  cam_jitter_s: 0.005
  sonar_latency_s: 0.005
  sonar_jitter_s: 0.001
  rate_hz: 10.0
trajectory:
  sweep:
    duration_s: 20.0
    pivot_m:
    - -0.6
    - 0.0
    - 0.55
    yaw_amp_deg: 45.0
    yaw_period_s: 10.0
    tilt_deg: -30.0
    tilt_amp_deg: 8.0
    tilt_period_s: 3.3
    drift_amp_m: 0.15
    drift_period_s: 20.0
  object_centric:
    d_start: 0.8
    d_end: 0.3
    approach_s: 12.0
    dwell_s: 1.0
    orbit_deg: 15.0
    orbit_period_s: 12.0
    transit_mps: 0.1
    off_vertical_deg: 30.0
    arm_base_m:
    - -0.8
    - 0.0
    - 1.25
    objects: null
scene:
  layout: default
  tank_radius_m: 1.05
  water_depth_m: 1.5
  floor_cell_m: 0.006
  floor_rms_m: 0.008
  texture_px: 1024
  stick_pipe_as_diameter: true
  objects: null
ground_truth:
  voxel_size_m: 0.01
  roi_min:
  - -0.45
  - -0.7
  - -0.05
  roi_max:
  - 0.85
  - 0.7
  - 0.6
  camera_depth: true
workers: 2
