# flowkit's default extraction pipeline: classical, CPU-only, no model weights.
# Stages run in this order; each reads only earlier ones. Override any field from the command line:
#   flowkit extract videos/ --out ds/ --set disparity.num_disparities=96 --set contact.alpha=0.5
# Field meanings, units and defaults: `flowkit stages`, docs/extraction.md and schemas/stages/.
name: default
dataset:
  horizon: 16            # H, contact-flow horizon in frames (paper Eq. 2)
  vcodec: h264           # chosen by benchmarks/bench_dataset.py (docs/dataset.md)
  commit_every: 100      # stage-and-swap commit after at most 100 episodes ...
  commit_interval_s: 60  # ... or 60 s of writing (each commit reopens the dataset; docs/dataset.md)
pixel_scale:
  reference_width_px: 640  # pixel lengths below (tracks2d windows and radii, tools radii) are for 640-px-wide
                           # images and scale with each episode's width (docs/extraction.md, "Pixel lengths")
stages:
  rectify:
    impl: opencv
    config: {alpha: 0.0, cache_frames: false}
  masks:
    impl: classical      # GrabCut at frame 0, DIS-flow propagation + colour refinement; `sam2` with a checkpoint
    config: {}
  disparity:
    impl: sgbm
    config: {working_distance_mm: [30, 200], block_size: 5, mode: sgbm_3way, uniqueness_ratio: 10,
             disp12_max_diff: 1, speckle_window_size: 100, speckle_range: 2, use_roi: true}
  depth:
    impl: stereo
    config: {min_depth_m: 0.005, max_depth_m: 2.0}
  queries:
    impl: fps
    config: {num_queries: 64}
  tracks2d:
    impl: lk             # pyramidal Lucas-Kanade + forward-backward check; `cotracker` with a checkpoint
    config: {}
  lift3d:
    impl: stereo
    config: {}
  tools:
    impl: stereo
    config: {d_closure_mm: 4.0}
  splines:
    impl: bspline
    config: {}
  contact:
    impl: filtered       # paper Eqs. 3-4
    config: {d_prox_mm: 5.0, lambda_mm: 2.0, alpha: 0.3, gamma: 0.8}
  pointclouds:
    impl: masked_depth
    config: {num_points: 1024}
