"""Feature keys of flowkit's LeRobot v3.0 contact-flow datasets: the one place they are spelled.

Shapes use K queries, N cloud points, H horizon steps. Every 3D quantity is in the canonical object
frame (identity orientation w.r.t. the world, origin at the centroid of the frame-0 object cloud), metres.
"""

from __future__ import annotations

IMAGE_LEFT = "observation.images.left"  # (3, H_img, W_img) video, left rectified image
IMAGE_RIGHT = "observation.images.right"  # (3, H_img, W_img) video, right rectified image
POINTCLOUD = "observation.pointcloud"  # (N, 3) float32, metres, object frame
POINTCLOUD_COUNT = "observation.pointcloud_count"  # (1,) int64, real (non-resampled) points in the cloud
QUERIES = "observation.queries"  # (K, 3) float32, q_t (last covered position while not covered), m, object frame
QUERY_VISIBILITY = "observation.query_visibility"  # (K,) float32 in {0, 1}, v_t^i
QUERY_KNOWN = "observation.query_known"  # (K,) float32 in {0, 1}: queries holds a position (covered now or before)
CONTACT = "observation.contact"  # (K,) float32 in [0, 1], filtered contact c_t^i (Eq. 4)
CONTACT_FLOW = "contact_flow"  # (K, H, 4) float32: displacement q_{t+h} - q_t (m) and c_{t+h} (Eqs. 1-2)
CONTACT_FLOW_VALID = "contact_flow_valid"  # (K, H) float32 in {0, 1}: displacement valid (tracked at t, t+h; inside)
CONTACT_VALID = "contact_flow_contact_valid"  # (K, H) float32 in {0, 1}: contact c_{t+h} valid (known at t; inside)


def jaw_midpoint(tool: int) -> str:
    """Key of tool ``tool``'s jaw midpoint p^jaw_t: (3,) float32, metres, object frame."""
    return f"observation.tool{tool}.jaw_midpoint"


def jaw_closed(tool: int) -> str:
    """Key of tool ``tool``'s jaw closure g_t: (1,) float32 in {0, 1}."""
    return f"observation.tool{tool}.jaw_closed"


def jaw_valid(tool: int) -> str:
    """Key of tool ``tool``'s jaw validity: (1,) float32 in {0, 1}, 0 where the jaw was not located
    (the midpoint is then written as 0, never NaN)."""
    return f"observation.tool{tool}.jaw_valid"


# Optional action labels from the simulator's gt/ for baselines; never read on the SurgFlow path.
STATE = (
    "observation.state"  # (8 * n_arms,) float32 per arm: x, y, z (m, object frame), qx, qy, qz, qw, jaw (rad)
)
ACTION = "action"  # (8 * n_arms,) float32: the next frame's state (the last frame repeats its own)

# Per-arm layout of STATE and ACTION.
STATE_NAMES_PER_ARM: tuple[str, ...] = ("x", "y", "z", "qx", "qy", "qz", "qw", "jaw")

# Video images and LeRobot's per-frame bookkeeping columns.
IMAGE_KEYS: tuple[str, ...] = (IMAGE_LEFT, IMAGE_RIGHT)
TASK = "task"
