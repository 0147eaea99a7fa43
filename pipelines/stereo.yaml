# Stereo depth only: rectify -> disparity -> depth, no prompts needed (e.g. to check a calibration or
# to benchmark stereo). `flowkit extract videos/ --out ds/ --pipeline stereo`
name: stereo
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
