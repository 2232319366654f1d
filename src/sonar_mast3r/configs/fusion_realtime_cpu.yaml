# CPU real-time preset: sparser matching queries (every 6th pixel in u and v: 5 440 at 512x384),
# the acoustic depth on every 4th pixel, a smaller descriptor window, fewer RANSAC hypotheses
# and GN iterations. Target: >= 5 frames/s with the classical backend at 512x384 on 2 cores
# (measure with benchmarks/fusion.py).
inherit: fusion.yaml
matching:
  query_stride: 6
  radius: 2
  dilation_max: 3
scale:
  acoustic_stride: 4     # D_A on a 128x96 grid of the 512x384 pixels
  ransac_iterations: 64
  ransac_max_eval: 8000
graph:
  max_iters: 6
  edge_candidates: 2
