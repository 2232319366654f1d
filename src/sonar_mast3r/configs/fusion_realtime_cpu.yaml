# CPU real-time preset: sparser matching queries and a smaller descriptor window
# (>= 5 frames/s with the classical backend at 512x384 on 2 cores; benchmarks/fusion.py).
inherit: fusion.yaml
matching:
  query_stride: 4
  radius: 2
  dilation_max: 3
scale:
  ransac_iterations: 64
  ransac_max_eval: 8000
graph:
  max_iters: 6
  edge_candidates: 2
