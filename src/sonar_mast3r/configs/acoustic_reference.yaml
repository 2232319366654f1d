# The published OASIS implementation (reference mode): voxel = 10 range bins (5.025 cm),
# translation-only frame gate, published grid of the tank recording.
mode: reference
sonar_downsample: 10
grid_origin: [-0.5, -1.2, -0.5]
grid_size: [2.4, 2.4, 1.3]
min_translation: 0.01
false_negative_rate: 0.5
preprocess:
  range_window: 20
  empty_ranges: 10
  occupancy_threshold: 1.0
  gate_sigma: 2.0
batch_frames: 64
device: cpu
