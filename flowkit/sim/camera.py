"""The simulated stereo endoscope: intrinsics, exact OpenGL matrices, depth conversion, viewpoints.

Conventions (same as :mod:`flowkit.calib.stereo`):

* Camera frames are OpenCV's: x right, y down, z forward (optical axis), metres.
* ``T_world_cam`` is the pose of the LEFT camera in the world: ``x_world = T_world_cam @ [x_cam, 1]``.
* The right camera is the left one shifted by ``baseline_m`` along the left camera's +x axis, with the
  same orientation, so ``x_right = x_left + T`` with ``T = (-baseline_m, 0, 0)`` and ``R = I``.
* Pixel centres sit at integer coordinates; the image spans ``[-0.5, width - 0.5]``.

The OpenGL projection matrix is derived from ``K`` (not from a field of view), so a point rendered at
pixel ``(u, v)`` satisfies ``(u, v) = K @ x_cam / z`` to rasterisation accuracy and the ``K`` written to
``calibration.json`` is exact.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from flowkit.errors import ConfigError

#: Column-flip from the OpenCV camera frame (y down, z forward) to the OpenGL one (y up, z backward).
_CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])


@dataclass(frozen=True, kw_only=True)
class StereoCameraConfig:
    """Intrinsics and rig geometry of the simulated stereo endoscope."""

    width: int = 640
    """Image width of one eye, pixels."""
    height: int = 480
    """Image height of one eye, pixels."""
    hfov_deg: float = 60.0
    """Horizontal field of view, degrees; sets ``fx = fy = (width / 2) / tan(hfov / 2)``."""
    baseline_m: float = 0.005
    """Distance between the two optical centres, metres (da Vinci endoscopes: about 5 mm)."""
    near_m: float = 0.01
    """Near clipping plane, metres."""
    far_m: float = 0.5
    """Far clipping plane, metres."""

    def __post_init__(self) -> None:
        for name in ("width", "height"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 16 or v > 4096:
                raise ConfigError(f"StereoCameraConfig.{name} = {v!r}; give an integer in [16, 4096] pixels")
        if not 10.0 <= self.hfov_deg <= 150.0:
            raise ConfigError(f"StereoCameraConfig.hfov_deg = {self.hfov_deg!r}; give degrees in [10, 150]")
        if not 0.0 < self.baseline_m <= 0.2:
            raise ConfigError(
                f"StereoCameraConfig.baseline_m = {self.baseline_m!r}; give metres in (0, 0.2] "
                "(did you pass millimetres?)"
            )
        if not 0.0 < self.near_m < self.far_m:
            raise ConfigError(
                f"StereoCameraConfig near_m={self.near_m!r}, far_m={self.far_m!r}; need 0 < near_m < far_m"
            )

    @property
    def K(self) -> np.ndarray:
        """(3, 3) float64 intrinsics of both eyes, pixels."""
        f = (self.width / 2.0) / math.tan(math.radians(self.hfov_deg) / 2.0)
        return np.array(
            [[f, 0.0, (self.width - 1) / 2.0], [0.0, f, (self.height - 1) / 2.0], [0.0, 0.0, 1.0]]
        )


def projection_matrix_gl(K: np.ndarray, width: int, height: int, near_m: float, far_m: float) -> list[float]:
    """OpenGL projection matrix (column-major, 16 floats) whose image of a point matches ``K`` exactly.

    Derivation: with ``u = fx X/Z + cx`` (OpenCV), pybullet's TinyRenderer samples image column ``i``
    at NDC ``x = 2 i / w - 1`` and image row ``j`` (top-down) at NDC ``y = 1 - 2 (j + 1) / h``
    (measured: ``tests/sim/test_camera.py``), so ``P[0,0] = 2 fx / w``, ``P[0,2] = 1 - 2 cx / w``,
    ``P[1,1] = 2 fy / h`` and ``P[1,2] = 2 (cy + 1) / h - 1`` put a point projecting to ``(u, v)`` on
    pixel ``(u, v)``.
    """
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    s = K[0, 1]
    n, f = near_m, far_m
    P = np.zeros((4, 4))
    P[0, 0] = 2.0 * fx / width
    P[0, 1] = -2.0 * s / width
    P[0, 2] = 1.0 - 2.0 * cx / width
    P[1, 1] = 2.0 * fy / height
    P[1, 2] = 2.0 * (cy + 1.0) / height - 1.0
    P[2, 2] = -(f + n) / (f - n)
    P[2, 3] = -2.0 * f * n / (f - n)
    P[3, 2] = -1.0
    return P.T.reshape(-1).tolist()


def view_matrix_gl(T_world_cam: np.ndarray) -> list[float]:
    """OpenGL view matrix (column-major, 16 floats) for an OpenCV-convention camera pose ``T_world_cam``."""
    T_world_gl = np.asarray(T_world_cam, dtype=np.float64) @ _CV_TO_GL
    return np.linalg.inv(T_world_gl).T.reshape(-1).tolist()


def render_depth_m(depth_buffer: np.ndarray, near_m: float, far_m: float) -> np.ndarray:
    """Convert an OpenGL depth buffer in [0, 1] to metric depth along the optical axis.

    Args:
        depth_buffer: (H, W) float, pybullet ``getCameraImage`` depth, non-linear in [0, 1].
        near_m, far_m: the clipping planes the projection matrix was built with, metres.

    Returns:
        (H, W) float32 ``z`` in the camera frame, metres (``far_m`` where nothing was hit).
    """
    d = np.asarray(depth_buffer, dtype=np.float64)
    return (far_m * near_m / (far_m - (far_m - near_m) * d)).astype(np.float32)


def look_at(eye_world: np.ndarray, target_world: np.ndarray, up_world=(0.0, 0.0, 1.0)) -> np.ndarray:
    """(4, 4) ``T_world_cam`` of an OpenCV camera at ``eye_world`` whose optical axis points at ``target_world``.

    The image "up" (-y) is as close as possible to ``up_world``.
    """
    eye = np.asarray(eye_world, dtype=np.float64)
    z = np.asarray(target_world, dtype=np.float64) - eye
    z /= np.linalg.norm(z)
    up = np.asarray(up_world, dtype=np.float64)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:  # looking straight along up: pick any perpendicular
        x = np.cross(z, [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


@dataclass(frozen=True, kw_only=True)
class Viewpoint:
    """A named endoscope placement relative to the scene centre, in spherical coordinates."""

    name: str
    distance_m: float
    """Distance from the scene target to the left camera, metres."""
    elevation_deg: float
    """Angle of the viewing ray above the tissue plane, degrees (90 = straight down)."""
    azimuth_deg: float
    """Direction the camera looks from, degrees about world +z, 0 = camera on the -y side."""
    jitter_m: float = 0.004
    """Random per-episode perturbation of the camera position, metres (``randomize=True``)."""
    jitter_deg: float = 2.0
    """Random per-episode perturbation of elevation and azimuth, degrees."""


#: Named viewpoints: ``default`` for training, ``similar`` a nearby one, ``extreme`` a low grazing view
#: with more self-occlusion of the object (transfer tests).
VIEWPOINTS: dict[str, Viewpoint] = {
    "default": Viewpoint(name="default", distance_m=0.14, elevation_deg=62.0, azimuth_deg=0.0),
    "similar": Viewpoint(name="similar", distance_m=0.13, elevation_deg=55.0, azimuth_deg=15.0),
    "extreme": Viewpoint(name="extreme", distance_m=0.13, elevation_deg=32.0, azimuth_deg=40.0),
}


def viewpoint_pose(
    viewpoint: str,
    target_world: np.ndarray,
    rng: np.random.Generator | None = None,
) -> np.ndarray:
    """(4, 4) ``T_world_cam`` for the named viewpoint looking at ``target_world``; jittered when ``rng`` given."""
    if viewpoint not in VIEWPOINTS:
        raise ConfigError(f"unknown viewpoint {viewpoint!r}; choose one of {sorted(VIEWPOINTS)}")
    vp = VIEWPOINTS[viewpoint]
    el, az, dist = vp.elevation_deg, vp.azimuth_deg, vp.distance_m
    offset = np.zeros(3)
    if rng is not None:
        el += rng.uniform(-vp.jitter_deg, vp.jitter_deg)
        az += rng.uniform(-vp.jitter_deg, vp.jitter_deg)
        offset = rng.uniform(-vp.jitter_m, vp.jitter_m, size=3)
    el_r, az_r = math.radians(el), math.radians(az)
    direction = np.array([math.sin(az_r) * math.cos(el_r), -math.cos(az_r) * math.cos(el_r), math.sin(el_r)])
    target = np.asarray(target_world, dtype=np.float64)
    eye = target + dist * direction + offset
    return look_at(eye, target + offset)


@dataclass(frozen=True, kw_only=True)
class Lighting:
    """TinyRenderer lighting for one episode (both eyes use the same)."""

    direction: tuple[float, float, float] = (0.2, -0.4, 1.0)
    color: tuple[float, float, float] = (1.0, 1.0, 1.0)
    ambient: float = 0.45
    diffuse: float = 0.55
    specular: float = 0.15

    @staticmethod
    def sample(rng: np.random.Generator) -> Lighting:
        """A slightly varied light, so episodes do not all look identical."""
        d = np.array([0.2, -0.4, 1.0]) + rng.uniform(-0.3, 0.3, size=3)
        c = 1.0 - rng.uniform(0.0, 0.12, size=3)
        return Lighting(
            direction=tuple(float(x) for x in d),
            color=tuple(float(x) for x in c),
            ambient=float(rng.uniform(0.38, 0.52)),
            diffuse=float(rng.uniform(0.45, 0.6)),
            specular=float(rng.uniform(0.05, 0.25)),
        )


@dataclass(frozen=True, kw_only=True)
class StereoView:
    """One rendered stereo frame: images, metric depth and segmentation for both eyes."""

    rgb_left: np.ndarray
    """(H, W, 3) uint8."""
    rgb_right: np.ndarray
    """(H, W, 3) uint8."""
    depth_left_m: np.ndarray
    """(H, W) float32 z in the left camera frame, metres."""
    depth_right_m: np.ndarray | None
    """(H, W) float32 z in the right camera frame, metres (None unless rendered with ``right_depth``)."""
    seg_left: np.ndarray
    """(H, W) int32 pybullet body unique id per pixel (-1 background)."""
    seg_right: np.ndarray | None
    """(H, W) int32 (None unless rendered with ``right_depth``)."""


@dataclass(frozen=True, kw_only=True)
class StereoRig:
    """A placed stereo endoscope: config plus the left camera pose ``T_world_cam``."""

    config: StereoCameraConfig
    T_world_cam: np.ndarray = field(default_factory=lambda: np.eye(4))
    """(4, 4) pose of the left camera in the world, OpenCV convention."""

    @property
    def K(self) -> np.ndarray:
        """(3, 3) intrinsics of both eyes."""
        return self.config.K

    @property
    def T_world_right(self) -> np.ndarray:
        """(4, 4) pose of the right camera: left shifted by the baseline along the left camera's +x."""
        T_left_right = np.eye(4)
        T_left_right[0, 3] = self.config.baseline_m
        return self.T_world_cam @ T_left_right

    def calibration(self):
        """The rig as a :class:`flowkit.calib.stereo.StereoCalibration` (zero distortion, R = I)."""
        from flowkit.calib.stereo import StereoCalibration

        K = self.K
        return StereoCalibration(
            K1=K,
            D1=np.zeros(5),
            K2=K,
            D2=np.zeros(5),
            image_size=(self.config.width, self.config.height),
            R=np.eye(3),
            T=np.array([-self.config.baseline_m, 0.0, 0.0]),
            T_world_cam=self.T_world_cam,
            source="flowkit.sim",
        )

    def project(self, points_world: np.ndarray, *, right: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Project world points into the left (or right) image.

        Args:
            points_world: (..., 3) metres, world frame.

        Returns:
            uv: (..., 2) float64 pixels (OpenCV, pixel centres at integers);
            z_m: (...,) depth along the optical axis, metres.
        """
        T = self.T_world_right if right else self.T_world_cam
        T_cam_world = np.linalg.inv(T)
        pts = np.asarray(points_world, dtype=np.float64)
        x_cam = pts @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
        z = x_cam[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uvw = x_cam @ self.K.T
            uv = uvw[..., :2] / uvw[..., 2:3]
        return uv, z

    def render(self, pybullet_client, lighting: Lighting, *, client_id: int, right_depth: bool = True) -> StereoView:
        """Render both eyes with TinyRenderer (works headless).

        Args:
            pybullet_client: the ``pybullet`` module.
            lighting: light for this episode.
            client_id: physics client to render.
            right_depth: also convert and return the right eye's depth and segmentation (geometry tests);
                the recorder only keeps the right RGB, so it skips them.
        """
        p = pybullet_client
        cfg = self.config
        P = projection_matrix_gl(self.K, cfg.width, cfg.height, cfg.near_m, cfg.far_m)
        out = {}
        for side, T in (("left", self.T_world_cam), ("right", self.T_world_right)):
            _, _, rgba, depth, seg = p.getCameraImage(
                cfg.width,
                cfg.height,
                viewMatrix=view_matrix_gl(T),
                projectionMatrix=P,
                renderer=p.ER_TINY_RENDERER,
                lightDirection=list(lighting.direction),
                lightColor=list(lighting.color),
                lightAmbientCoeff=lighting.ambient,
                lightDiffuseCoeff=lighting.diffuse,
                lightSpecularCoeff=lighting.specular,
                shadow=0,
                physicsClientId=client_id,
            )
            rgba = np.asarray(rgba, dtype=np.uint8).reshape(cfg.height, cfg.width, 4)
            out[f"rgb_{side}"] = np.ascontiguousarray(rgba[..., :3])
            if side == "right" and not right_depth:
                out["depth_right_m"], out["seg_right"] = None, None
                continue
            out[f"depth_{side}_m"] = render_depth_m(
                np.asarray(depth, dtype=np.float64).reshape(cfg.height, cfg.width), cfg.near_m, cfg.far_m
            )
            out[f"seg_{side}"] = np.asarray(seg, dtype=np.int32).reshape(cfg.height, cfg.width)
        return StereoView(**out)


@dataclass(frozen=True, kw_only=True)
class CameraMotion:
    """A smoothly moving endoscope (off by default): a slow sinusoidal pan, tilt and translation about the
    frame-0 pose, as a hand-held or re-positioned endoscope drifts during a demonstration.

    At time ``t`` (seconds from the first recorded frame) with phase ``s = sin(2 pi t / period_s)`` and
    ``c = 1 - cos(2 pi t / period_s)``, the left camera moves in its own frame-0 axes by
    ``translation_mm * (s, 0.5 c, 0.3 s)`` (right, down, forward) and turns by ``rotation_deg * s`` about its
    y axis (pan) and ``0.5 * rotation_deg * c`` about its x axis (tilt). Every term is 0 at ``t = 0``, so
    frame 0 is the viewpoint's pose and ``calibration.json``'s ``T_world_cam`` stays the frame-0 camera.
    """

    translation_mm: float = 4.0
    """Amplitude of the translation, millimetres."""
    rotation_deg: float = 3.0
    """Amplitude of the pan (the tilt is half of it), degrees."""
    period_s: float = 8.0
    """Period of the motion, seconds (a demonstration lasts 5-20 s)."""

    def __post_init__(self) -> None:
        if not 0.0 <= self.translation_mm <= 50.0:
            raise ConfigError(f"CameraMotion.translation_mm = {self.translation_mm!r}; give millimetres in [0, 50]")
        if not 0.0 <= self.rotation_deg <= 30.0:
            raise ConfigError(f"CameraMotion.rotation_deg = {self.rotation_deg!r}; give degrees in [0, 30]")
        if not self.period_s > 0.0:
            raise ConfigError(f"CameraMotion.period_s = {self.period_s!r}; give seconds > 0")

    def T_cam0_camt(self, t_s: float) -> np.ndarray:
        """(4, 4) float64 pose of the left camera at time ``t_s`` in the frame-0 left camera (OpenCV axes)."""
        w = 2.0 * math.pi * float(t_s) / self.period_s
        s, c = math.sin(w), 1.0 - math.cos(w)
        pan, tilt = math.radians(self.rotation_deg) * s, math.radians(0.5 * self.rotation_deg) * c
        cy, sy, cx, sx = math.cos(pan), math.sin(pan), math.cos(tilt), math.sin(tilt)
        R_pan = np.array([[cy, 0.0, sy], [0.0, 1.0, 0.0], [-sy, 0.0, cy]])
        R_tilt = np.array([[1.0, 0.0, 0.0], [0.0, cx, -sx], [0.0, sx, cx]])
        T = np.eye(4)
        T[:3, :3] = R_pan @ R_tilt
        T[:3, 3] = 1e-3 * self.translation_mm * np.array([s, 0.5 * c, 0.3 * s])
        return T

    def T_world_cam(self, T_world_cam0: np.ndarray, t_s: float) -> np.ndarray:
        """(4, 4) pose of the left camera in the world at ``t_s``, given its frame-0 pose ``T_world_cam0``."""
        return np.asarray(T_world_cam0, dtype=np.float64) @ self.T_cam0_camt(t_s)

    @staticmethod
    def parse(text: str) -> CameraMotion | None:
        """``"MM,DEG"`` or ``"MM,DEG,PERIOD_S"`` (``flowkit sim record --camera-motion``) -> a motion; ``""``,
        ``"0"`` or ``"off"`` -> None (a still endoscope)."""
        t = text.strip().lower()
        if t in ("", "0", "off", "none"):
            return None
        try:
            vals = [float(v) for v in t.split(",")]
        except ValueError:
            vals = []
        if len(vals) not in (2, 3):
            raise ConfigError(f"--camera-motion must look like MM,DEG or MM,DEG,PERIOD_S (e.g. 4,3 or 4,3,8), got {text!r}")
        return CameraMotion(**dict(zip(("translation_mm", "rotation_deg", "period_s"), vals)))
