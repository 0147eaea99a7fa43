"""Small, pure geometry helpers shared by the extraction stages.

- :mod:`flowkit.geometry.fps`: farthest point sampling.
- :mod:`flowkit.geometry.sampling`: sub-pixel sampling of images with invalid (NaN) pixels.
- :mod:`flowkit.geometry.frames`: back-projection and the camera -> world -> object frame chain.
"""

from flowkit.geometry.fps import farthest_point_sampling
from flowkit.geometry.frames import (
    backproject,
    object_origin_world,
    transform_points,
    world_to_object,
)
from flowkit.geometry.sampling import bilinear_sample, window_median

__all__ = [
    "backproject",
    "bilinear_sample",
    "farthest_point_sampling",
    "object_origin_world",
    "transform_points",
    "window_median",
    "world_to_object",
]
