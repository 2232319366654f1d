# Tiny simulator config for tests and CI: small images, coarse floor and textures, fewer sonar
# rays; geometry, objects, optics and trajectories are the defaults (sampled faster).
name: tiny
camera_frames: 30
sonar_frames: 60
camera:
  width: 256
  height: 192
sonar:
  el_rays: 32
  az_subrays: 1
scene:
  floor_cell_m: 0.01
  texture_px: 256
ground_truth:
  voxel_size_m: 0.02
