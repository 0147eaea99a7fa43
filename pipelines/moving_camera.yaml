# The default pipeline plus `egomotion`, for recordings with a moving endoscope (docs/extraction.md,
# "Moving endoscopes"): the camera's motion is estimated from the static background and lift3d, tools and
# pointclouds express every frame in the frame-0 camera, so camera motion does not become object flow.
#   flowkit extract videos/ --out ds/ --pipeline moving_camera
# A recorded pose stream instead (a CSV, docs/extraction.md): --set egomotion.impl=recorded reads
#   camera_poses.csv beside each recording (egomotion.path: a relative path resolves in the recording's
#   folder, or give an absolute one with {episode}, e.g. 'egomotion.path=/data/poses/{episode}.csv').
# Online (flowkit deploy --perception online, OnlinePerception) this pipeline runs as is: egomotion: pnp is
#   causal and gives the offline numbers; egomotion: recorded is offline only (refused online).
name: moving_camera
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
             disp12_max_diff: 1, speckle_window_size: 100, speckle_range: 2,
             use_roi: false}  # egomotion needs the background's depth, not only the object's and tools'
  depth:
    impl: stereo
    config: {min_depth_m: 0.005, max_depth_m: 2.0}
  egomotion:
    impl: pnp            # background corners tracked against keyframes + RANSAC PnP on stereo depth
    config: {}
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
