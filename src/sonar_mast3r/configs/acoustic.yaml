# Acoustic carving, exact mode with the paper's 5 cm voxels (sonar_mast3r.acoustic.carve.CarveConfig).
# grid_origin / grid_size: leave unset to use the dataset's published grid (OASIS folders) or
# the reach of the sonar poses.
mode: exact
voxel_size: 0.05
min_translation: 0.01      # m: a frame is carved when it moved this much ...
min_rotation_deg: 2.0      # ... or rotated this much since the last carved frame
false_negative_rate: 0.5   # occupied when occ/obs > 1 - 0.5
footprint_scale: 0.5       # a voxel reads returns within +-0.5*v/2 of its centre
preprocess:
  range_window: 20
  empty_ranges: 10
  occupancy_threshold: 1.0
  gate_sigma: 2.0
batch_frames: 16
device: cpu
