# flowkit's default extraction pipeline: classical, CPU-only, no model weights.
# Stages run in this order; each reads only earlier ones. Override any field from the command line:
#   flowkit extract videos/ --out ds/ --set disparity.num_disparities=96 --set disparity.impl=sgbm
# Field meanings, units and defaults: `flowkit stages` and docs/extraction.md.
name: default
dataset:
  horizon: 16            # H, contact-flow horizon in frames (paper Eq. 2)
stages:
  rectify:
    impl: opencv
    config: {alpha: 0.0, cache_frames: false}
  disparity:
    impl: sgbm
    config: {num_disparities: 64, block_size: 5, mode: sgbm_3way, uniqueness_ratio: 10,
             disp12_max_diff: 1, speckle_window_size: 100, speckle_range: 2}
  depth:
    impl: stereo
    config: {min_depth_m: 0.005, max_depth_m: 2.0}
