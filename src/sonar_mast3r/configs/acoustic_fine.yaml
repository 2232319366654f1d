# Exact mode at 1 cm (slower, sparser observations per voxel than 5 cm).
mode: exact
voxel_size: 0.01
min_translation: 0.01
min_rotation_deg: 2.0
false_negative_rate: 0.5
batch_frames: 16
device: cpu
