# Stereo depth only: rectify -> disparity -> depth, no prompts needed (e.g. to check a calibration or
# to benchmark stereo). `flowkit extract videos/ --out ds/ --pipeline stereo`
name: stereo
stages:
  rectify:
    impl: opencv
    config: {alpha: 0.0, cache_frames: false}
  disparity:
    impl: sgbm
    config: {working_distance_mm: [30, 200], block_size: 5, mode: sgbm_3way, uniqueness_ratio: 10,
             disp12_max_diff: 1, speckle_window_size: 100, speckle_range: 2}
  depth:
    impl: stereo
    config: {min_depth_m: 0.005, max_depth_m: 2.0}
  stereo_check:
    impl: features       # does the calibration fit the images? rows, swapped eyes, relative pose (pycolmap)
    config: {frames_checked: 5}
