"""The stereo rig: intrinsics, distortion and extrinsics of a calibrated camera pair.

Conventions (see ``docs/calibration.md``):

* Camera frames are OpenCV's: x right, y down, z forward (optical axis), metres.
* ``R``, ``T`` map a point from the left camera frame into the right camera frame,
  ``x_right = R @ x_left + T`` (``cv2.stereoCalibrate``). For a usual rig whose right eye sits
  ``B`` metres to the right of the left eye, ``T ~ (-B, 0, 0)``.
* ``T_world_cam`` is the pose of the left (unrectified) camera in the world frame:
  ``x_world = T_world_cam @ [x_cam, 1]``.
* Pixel centres are at integer coordinates (OpenCV), so the image spans ``[-0.5, width - 0.5]``.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from flowkit.errors import CalibrationError
from flowkit.schemas import load_schema, schema_problem

#: ``"format"`` value of flowkit's own calibration JSON (``schemas/calibration.schema.json``).
CALIBRATION_FORMAT = "flowkit.stereo_calibration"
#: Version of that JSON format this module writes and reads.
CALIBRATION_VERSION = 1
_SCHEMA = load_schema("calibration")
#: Distortion vector lengths OpenCV accepts: (k1,k2,p1,p2[,k3[,k4,k5,k6[,s1..s4[,tx,ty]]]]); read from
#: ``schemas/calibration.schema.json`` (``$defs.camera.properties.D.anyOf``), the one place they are written.
VALID_DISTORTION_LENGTHS = tuple(sorted({
    n for alt in _SCHEMA["$defs"]["camera"]["properties"]["D"]["anyOf"]
    for n in range(alt.get("minItems", 0), alt["maxItems"] + 1)
}))
#: Largest plausible stereo baseline; surgical endoscopes are ~4-6 mm, bench rigs a few cm.
MAX_BASELINE_M = 0.5
#: Smallest plausible stereo baseline (the smallest stereo endoscopes are ~3 mm): a 5 um baseline is a
#: unit error, and gives depth noise of metres.
MIN_BASELINE_M = 5e-4
#: Smallest and largest plausible image side, pixels (a 1x1 "image" passes every shape check); read from the
#: schema's ``image_size`` so that every format is held to the range the JSON schema states.
MIN_IMAGE_PX = int(_SCHEMA["properties"]["image_size"]["items"]["minimum"])
MAX_IMAGE_PX = int(_SCHEMA["properties"]["image_size"]["items"]["maximum"])
#: Focal lengths, in units of the image width, between a 169 deg and a 0.6 deg field of view.
MIN_FOCAL_PER_WIDTH = 0.05
MAX_FOCAL_PER_WIDTH = 100.0
#: The principal point lies at least this fraction of the image size inside every border: (0, 0), a
#: corner, passed validation and then gave 100 % NaN depth.
PRINCIPAL_POINT_MARGIN = 0.05
#: Tolerance on ``R^T R = I`` and ``det R = 1``.
ROTATION_TOL = 1e-6


class CalibrationWarning(UserWarning):
    """A calibration was used on an assumption the user should confirm (e.g. an image size taken from the
    recording because the file has none)."""


def calibration_error(source: str, field_name: str, problem: str, fix: str) -> CalibrationError:
    """Build a ``CalibrationError`` that reads ``<problem> (<source>: <field>); <fix>``."""
    return CalibrationError(f"{problem} ({source}: {field_name}); {fix}")


def _as_matrix(value: Any, shape: tuple[int, ...], *, source: str, field_name: str) -> np.ndarray:
    """Return ``value`` as a read-only float64 array of ``shape``, or raise naming the field."""
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError) as exc:
        raise calibration_error(
            source, field_name, f"{field_name} is not numeric ({exc})", f"give {field_name} as numbers"
        ) from None
    if arr.shape != shape:
        if arr.size == int(np.prod(shape)) and arr.ndim <= 2:
            arr = arr.reshape(shape)
        else:
            raise calibration_error(
                source,
                field_name,
                f"{field_name} has shape {arr.shape} but must be {shape}",
                f"give {field_name} as a {'x'.join(map(str, shape))} matrix",
            )
    _check_finite(arr, source=source, field_name=field_name)
    arr = np.ascontiguousarray(arr)
    arr.flags.writeable = False
    return arr


def _check_finite(arr: np.ndarray, *, source: str, field_name: str) -> None:
    if not np.all(np.isfinite(arr)):
        raise calibration_error(
            source,
            field_name,
            f"{field_name} contains NaN or inf",
            "the calibration file is corrupt or the calibration failed; recalibrate",
        )


def _as_distortion(value: Any, *, source: str, field_name: str) -> np.ndarray:
    try:
        arr = np.array(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError, OverflowError) as exc:
        raise calibration_error(
            source, field_name, f"{field_name} is not numeric ({exc})", f"give {field_name} as numbers"
        ) from None
    if arr.size not in VALID_DISTORTION_LENGTHS:
        raise calibration_error(
            source,
            field_name,
            f"{field_name} has {arr.size} coefficients but OpenCV accepts {VALID_DISTORTION_LENGTHS}",
            "give (k1, k2, p1, p2[, k3[, k4, k5, k6[, s1, s2, s3, s4[, tx, ty]]]])",
        )
    _check_finite(arr, source=source, field_name=field_name)
    arr.flags.writeable = False
    return arr


def _check_rotation(R: np.ndarray, *, source: str, field_name: str, fix: str) -> None:
    """Raise unless ``R`` is orthonormal with determinant +1 (to ``ROTATION_TOL``)."""
    with np.errstate(over="ignore", invalid="ignore"):  # 1e300 entries: refused below, not warned about
        orth_err = float(np.max(np.abs(R.T @ R - np.eye(3))))
        det = float(np.linalg.det(R))
    if not (orth_err <= ROTATION_TOL and abs(det - 1.0) <= ROTATION_TOL):  # NaN (inf - inf) is refused too
        problem = f"{field_name} is not a rotation matrix (max |R^T R - I| = {orth_err:.2e}, det = {det:.6f}"
        problem += ", a reflection)" if det < 0 else ")"
        raise calibration_error(source, field_name, problem, fix)


def _check_intrinsics(K: np.ndarray, *, source: str, field_name: str) -> None:
    fx, fy = K[0, 0], K[1, 1]
    if not (fx > 0 and fy > 0):
        raise calibration_error(
            source,
            field_name,
            f"focal length must be positive but {field_name} has fx={fx:g}, fy={fy:g}",
            f"{field_name} must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] in pixels",
        )
    if np.max(np.abs(K[2] - (0.0, 0.0, 1.0))) > 1e-9 or abs(K[1, 0]) > 1e-9:
        raise calibration_error(
            source,
            field_name,
            f"{field_name} is not an intrinsics matrix (last row {K[2].tolist()}, K[1,0]={K[1, 0]:g})",
            f"{field_name} must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] in pixels",
        )


def _check_intrinsics_in_image(K: np.ndarray, image_size: tuple[int, int], *, source: str, field_name: str) -> None:
    """Raise unless the focal lengths and the principal point of ``K`` are possible for ``image_size``."""
    w, h = image_size
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    for name, f, side in (("fx", fx, w), ("fy", fy, h)):
        lo, hi = max(1.0, MIN_FOCAL_PER_WIDTH * max(w, h)), MAX_FOCAL_PER_WIDTH * max(w, h)
        if not lo <= f <= hi:
            raise calibration_error(
                source, field_name,
                f"{field_name} {name} = {f:g} px is not a possible focal length for a {w}x{h} image "
                f"(expected {lo:g} to {hi:g} px, a 169 to 0.6 deg field of view)",
                f"{field_name} must be in pixels of this image size; was it normalised, or given in mm?",
            )
    mx, my = PRINCIPAL_POINT_MARGIN * w, PRINCIPAL_POINT_MARGIN * h
    if not (mx <= cx <= w - 1 - mx and my <= cy <= h - 1 - my):
        raise calibration_error(
            source, field_name,
            f"{field_name} principal point (cx, cy) = ({cx:g}, {cy:g}) px is not inside the {w}x{h} image "
            f"(expected cx in [{mx:g}, {w - 1 - mx:g}], cy in [{my:g}, {h - 1 - my:g}])",
            f"{field_name} must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] in pixels with (cx, cy) near the "
            "image centre; check image_size and that cx, cy were not left at 0",
        )


def _identity4() -> np.ndarray:
    return np.eye(4)


@dataclass(frozen=True, kw_only=True, eq=False)
class StereoCalibration:
    """A calibrated stereo pair, validated on construction.

    Arrays are stored as read-only float64 copies, so a calibration is safe to share and to hash.
    """

    K1: np.ndarray
    """(3, 3) float64 left intrinsics ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]``, pixels."""
    D1: np.ndarray
    """(n,) float64 left OpenCV distortion (k1, k2, p1, p2[, k3[, k4, k5, k6 ...]]), n in {0,4,5,8,12,14}."""
    K2: np.ndarray
    """(3, 3) float64 right intrinsics, pixels."""
    D2: np.ndarray
    """(n,) float64 right OpenCV distortion."""
    image_size: tuple[int, int]
    """(width, height) of one eye, pixels."""
    R: np.ndarray
    """(3, 3) rotation from the left to the right camera frame: ``x_right = R @ x_left + T``."""
    T: np.ndarray
    """(3,) translation from the left to the right camera frame, metres."""
    T_world_cam: np.ndarray = field(default_factory=_identity4)
    """(4, 4) pose of the left (unrectified) camera in the world frame."""
    source: str = "<memory>"
    """File the values came from; named in error messages."""

    def __post_init__(self) -> None:
        src = self.source
        set_ = object.__setattr__
        for name in ("K1", "K2"):
            K = _as_matrix(getattr(self, name), (3, 3), source=src, field_name=name)
            _check_intrinsics(K, source=src, field_name=name)
            set_(self, name, K)
        for name in ("D1", "D2"):
            set_(self, name, _as_distortion(getattr(self, name), source=src, field_name=name))
        set_(self, "image_size", _as_image_size(self.image_size, source=src))
        for name in ("K1", "K2"):
            _check_intrinsics_in_image(getattr(self, name), self.image_size, source=src, field_name=name)

        R = _as_matrix(self.R, (3, 3), source=src, field_name="R")
        _check_rotation(
            R,
            source=src,
            field_name="R",
            fix="R must be the 3x3 left-to-right rotation from stereoCalibrate (not a Rodrigues vector)",
        )
        set_(self, "R", R)

        T = _as_matrix(self.T, (3,), source=src, field_name="T")
        baseline = float(np.linalg.norm(T))
        if baseline == 0.0:
            raise calibration_error(
                src,
                "T",
                "baseline |T| is 0",
                "T must be the left-to-right translation in metres from stereoCalibrate; "
                "a zero baseline cannot give depth",
            )
        if baseline < MIN_BASELINE_M:
            raise calibration_error(
                src,
                "T",
                f"baseline |T| = {baseline * 1e3:g} mm is smaller than {MIN_BASELINE_M * 1e3:g} mm, the smallest "
                "stereo endoscope's",
                "T must be the left-to-right translation in metres; was it given in km, or scaled twice?",
            )
        if baseline > MAX_BASELINE_M:
            raise calibration_error(
                src,
                "T",
                f"baseline |T| = {baseline:g} m is larger than {MAX_BASELINE_M} m",
                "T must be in metres; did you give millimetres? (set T_units: mm in OpenCV files)",
            )
        set_(self, "T", T)

        T_wc = _as_matrix(self.T_world_cam, (4, 4), source=src, field_name="T_world_cam")
        fix = "T_world_cam must be a rigid transform [[R, t], [0, 0, 0, 1]] (rotation, translation in m)"
        if np.max(np.abs(T_wc[3] - (0.0, 0.0, 0.0, 1.0))) > 1e-9:
            raise calibration_error(
                src, "T_world_cam", f"T_world_cam last row is {T_wc[3].tolist()}, not [0, 0, 0, 1]", fix
            )
        _check_rotation(T_wc[:3, :3], source=src, field_name="T_world_cam", fix=fix)
        set_(self, "T_world_cam", T_wc)

    # ------------------------------------------------------------------ queries

    @property
    def baseline_m(self) -> float:
        """Distance between the two optical centres, metres (``|T|``)."""
        return float(np.linalg.norm(self.T))

    @property
    def width(self) -> int:
        """Width of one eye, pixels."""
        return self.image_size[0]

    @property
    def height(self) -> int:
        """Height of one eye, pixels."""
        return self.image_size[1]

    def check_image_size(self, width: int, height: int, *, what: str) -> None:
        """Raise ``CalibrationError`` unless ``width x height`` matches ``image_size``.

        ``what`` names the image in the message, e.g. ``"left video"`` ->
        ``left video is 640x480 but calibration says 1280x1024 (calib.yaml: image_size); ...``.
        """
        w, h = self.image_size
        if (int(width), int(height)) == (w, h):
            return
        fix = "recalibrate or pass the calibration that matches this recording"
        hint = size_mismatch_hint(self.image_size, (int(width), int(height)))
        if hint:
            fix = f"{hint}; otherwise {fix}"
        raise calibration_error(
            self.source, "image_size", f"{what} is {width}x{height} but calibration says {w}x{h}", fix
        )

    def fingerprint(self) -> str:
        """SHA-256 hex digest of the numeric content, for cache keys.

        Values are rounded to 12 significant digits so that a save/load round trip keeps the
        fingerprint; trailing zero distortion coefficients are dropped (``(k1,k2,p1,p2)`` and
        ``(k1,k2,p1,p2,0)`` describe the same camera). ``source`` is not part of it.
        """
        parts = [f"{CALIBRATION_FORMAT}/{CALIBRATION_VERSION}", "size", *map(str, self.image_size)]
        for name in ("K1", "D1", "K2", "D2", "R", "T", "T_world_cam"):
            arr = getattr(self, name).reshape(-1)
            if name in ("D1", "D2"):
                nz = np.flatnonzero(arr)
                arr = arr[: nz[-1] + 1] if nz.size else arr[:0]
            parts.append(name)
            parts.extend(_round12(float(x)) for x in arr)
        return hashlib.sha256(" ".join(parts).encode()).hexdigest()

    def scaled(self, width: int, height: int) -> StereoCalibration:
        """The same rig seen at another resolution (e.g. a low-res run on resized videos).

        Focal lengths scale by ``width / self.width`` and ``height / self.height``; principal points
        follow OpenCV's pixel-centre convention (the one ``cv2.resize`` uses):
        ``cx' = (cx + 0.5) * sx - 0.5``. Distortion, ``R``, ``T`` and ``T_world_cam`` are unchanged.
        """
        new_size = _as_image_size((width, height), source=self.source, field_name="scaled(width, height)")
        sx = new_size[0] / self.image_size[0]
        sy = new_size[1] / self.image_size[1]

        def scale_K(K: np.ndarray) -> np.ndarray:
            S = np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]])
            return S @ K

        return StereoCalibration(
            K1=scale_K(self.K1),
            D1=self.D1,
            K2=scale_K(self.K2),
            D2=self.D2,
            image_size=new_size,
            R=self.R,
            T=self.T,
            T_world_cam=self.T_world_cam,
            source=f"{self.source} scaled to {new_size[0]}x{new_size[1]}",
        )

    def scaled_by(self, factor: float) -> StereoCalibration:
        """The same rig on images resized by ``factor`` (``flowkit extract --calibration-scale``).

        The new size is ``image_size * factor`` rounded to whole pixels, and the intrinsics follow that
        size exactly as in :meth:`scaled` (``fx' = fx * w' / w``, ``cx' = (cx + 0.5) * w' / w - 0.5``).
        """
        f = float(factor)
        if not (np.isfinite(f) and f > 0):
            raise calibration_error(
                self.source, "calibration_scale", f"scale factor is {factor!r}",
                "give a positive number, e.g. 0.5 for a video at half the calibrated resolution",
            )
        w, h = self.image_size
        return self.scaled(max(1, round(w * f)), max(1, round(h * f)))

    def cropped(self, x: int, y: int, width: int, height: int) -> StereoCalibration:
        """The same rig seen through a crop of both eyes (``flowkit extract --calibration-crop``).

        ``(x, y)`` is the crop's top-left pixel in the calibrated image and ``width x height`` its size,
        pixels. A pixel ``(u, v)`` of the calibrated image is ``(u - x, v - y)`` in the crop, so
        ``cx' = cx - x``, ``cy' = cy - y`` in both eyes; focal lengths, distortion, ``R``, ``T`` and
        ``T_world_cam`` are unchanged. The crop must lie inside the calibrated image.
        """
        fix = (
            "give the crop as X,Y,W,H in pixels of the calibrated image: its top-left corner and its size "
            f"(inside {self.width}x{self.height})"
        )
        try:
            vals = [int(v) for v in (x, y, width, height)]
            exact = all(float(v) == float(i) for v, i in zip((x, y, width, height), vals))
        except (TypeError, ValueError, OverflowError):
            exact = False
        if not exact:
            raise calibration_error(self.source, "calibration_crop", f"crop is {(x, y, width, height)!r}", fix)
        x, y, width, height = vals
        if x < 0 or y < 0 or width <= 0 or height <= 0 or x + width > self.width or y + height > self.height:
            raise calibration_error(
                self.source, "calibration_crop",
                f"crop {x},{y},{width},{height} (x, y, width, height) is not inside the calibrated "
                f"{self.width}x{self.height} image",
                fix,
            )
        shift = np.array([[1.0, 0.0, -x], [0.0, 1.0, -y], [0.0, 0.0, 1.0]])
        return StereoCalibration(
            K1=shift @ self.K1,
            D1=self.D1,
            K2=shift @ self.K2,
            D2=self.D2,
            image_size=(width, height),
            R=self.R,
            T=self.T,
            T_world_cam=self.T_world_cam,
            source=f"{self.source} cropped to {x},{y},{width},{height}",
        )

    # ------------------------------------------------------------------ serialisation

    def to_dict(self) -> dict:
        """flowkit's JSON form (``schemas/calibration.schema.json``), plain lists and numbers."""
        return {
            "format": CALIBRATION_FORMAT,
            "version": CALIBRATION_VERSION,
            "image_size": list(self.image_size),
            "left": {"K": self.K1.tolist(), "D": self.D1.tolist()},
            "right": {"K": self.K2.tolist(), "D": self.D2.tolist()},
            "R": self.R.tolist(),
            "T_m": self.T.tolist(),
            "T_world_cam": self.T_world_cam.tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict, *, source: str = "<memory>") -> StereoCalibration:
        """Build from flowkit's JSON form; ``source`` names the file in error messages.

        The structure (required keys, unknown keys, types, shapes, the image size's range, distortion lengths,
        format and version) is checked against ``schemas/calibration.schema.json``: a ``CalibrationError``
        names the field as a JSON path (``left.K[2]``) and gives the schema's description of it as the fix.
        The numeric checks no schema can state (a rotation, possible intrinsics, the baseline) follow in
        ``__post_init__``, as for every other format.
        """
        bad = schema_problem(d, "calibration")
        if bad is not None:
            if bad.keyword in ("additionalProperties", "unevaluatedProperties"):
                fix = f"rename or remove it; {_FLOWKIT_FIX}"
            elif bad.field == "version":
                fix = "upgrade flowkit or re-export the calibration"
            else:
                fix = f"give {bad.expected}; {_FLOWKIT_FIX}" if bad.expected else _FLOWKIT_FIX
            name = bad.field.rsplit(".", 1)[-1]
            problem = f"missing key {bad.field!r}" if bad.problem == "missing" else (
                bad.problem if bad.problem.startswith("unknown key")
                else f"{name} {bad.problem}" if bad.problem.startswith("is ") else f"{name}: {bad.problem}")
            if bad.others:
                problem += f" ({bad.others} more problem{'s' if bad.others > 1 else ''} in the file)"
            raise calibration_error(source, bad.field, problem, fix)

        kwargs: dict[str, Any] = {}
        if "T_world_cam" in d and d["T_world_cam"] is not None:
            kwargs["T_world_cam"] = d["T_world_cam"]
        return cls(
            K1=d["left"]["K"],
            D1=d["left"]["D"],
            K2=d["right"]["K"],
            D2=d["right"]["D"],
            image_size=d["image_size"],
            R=d["R"],
            T=d["T_m"],
            source=source,
            **kwargs,
        )

    def save(self, path: Path | str) -> Path:
        """Write flowkit's calibration JSON to ``path`` atomically (temp file + rename); return the path."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        text = json.dumps(self.to_dict(), indent=2) + "\n"
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as f:
                f.write(text)
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        return path

    def __repr__(self) -> str:
        fx, fy = self.K1[0, 0], self.K1[1, 1]
        return (
            f"StereoCalibration({self.image_size[0]}x{self.image_size[1]}, fx={fx:.1f}, fy={fy:.1f}, "
            f"baseline_m={self.baseline_m:.5f}, source={self.source!r})"
        )


_FLOWKIT_FIX = (
    "write it with StereoCalibration.save() or follow schemas/calibration.schema.json "
    '({"format": "flowkit.stereo_calibration", "version": 1, "image_size", "left", "right", "R", "T_m"})'
)


def refuse_unknown_keys(node: dict, valid: tuple[str, ...] | list[str], *, source: str, where: str, fix: str,
                        ignored: tuple[str, ...] = ()) -> None:
    """Raise :class:`CalibrationError` for the first key of ``node`` not in ``valid`` (nor ``ignored``),
    naming the nearest valid key (``difflib.get_close_matches``): a misspelled key used to be dropped
    silently, leaving a default or another key's value in its place."""
    import difflib

    for key in node:
        if key in valid or key in ignored:
            continue
        near = difflib.get_close_matches(str(key), list(valid), n=1, cutoff=0.6)
        hint = f"did you mean {near[0]!r}?" if near else f"valid keys: {', '.join(valid)}"
        raise calibration_error(source, f"{where}{key}", f"unknown key {key!r} ({hint})", f"rename or remove it; {fix}")


def _short_factor(value: float, ok) -> str:
    """The shortest decimal writing of ``value`` (up to 12 significant digits) for which ``ok(float)`` holds."""
    for digits in range(1, 13):
        text = f"{value:.{digits}g}"
        if ok(float(text)):
            return text
    return repr(value)


def size_mismatch_hint(calib_size: tuple[int, int], image_size: tuple[int, int]) -> str | None:
    """The ``flowkit extract`` flags that make a calibration of ``calib_size`` fit ``image_size``, as a
    sentence, or None when no crop or resize of the calibrated image gives that size.

    The hint offers each that fits: a resize, ``--calibration-scale S`` (same aspect ratio); a crop,
    ``--calibration-crop X,Y,w,h`` (the video fits inside the calibrated image); else a crop resized by
    ``S = max(w / W, h / H) < 1``, ``--calibration-crop X,Y,W',H' --calibration-scale S``. ``X,Y`` is given
    for a centred crop, as a guess: which one made the video only its maker knows.
    """
    W, H = calib_size
    w, h = image_size
    if (w, h) == (W, H) or min(w, h, W, H) <= 0:
        return None
    head = f"the calibration is {W}x{H}, the video {w}x{h}"

    def resized(s: float) -> bool:
        return round(W * s) == w and round(H * s) == h

    options = []
    same_aspect = resized(w / W)
    if same_aspect:
        s = _short_factor(w / W, resized)
        options.append(
            f"if the video was resized after calibration, pass --calibration-scale {s} "
            f"(Python: calibration.scaled_by({s}))"
        )
    if w <= W and h <= H:
        options.append(
            f"if the video is a crop of the calibrated image, pass --calibration-crop X,Y,{w},{h} with X,Y its "
            f"top-left corner in the calibrated image ({(W - w) // 2},{(H - h) // 2} if it was centred)"
        )
    scale = max(w / W, h / H)
    cw, ch = min(W, round(w / scale)), min(H, round(h / scale))

    def crop_resized(s: float) -> bool:
        return round(cw * s) == w and round(ch * s) == h

    if not same_aspect and scale < 1 and (cw, ch) != (w, h) and crop_resized(scale):  # a crop, then a downscale
        s = _short_factor(scale, crop_resized)
        options.append(
            f"if it is a {cw}x{ch} crop of the calibrated image resized by {s}, pass --calibration-crop "
            f"X,Y,{cw},{ch} --calibration-scale {s} with X,Y the crop's top-left corner in the calibrated image "
            f"({(W - cw) // 2},{(H - ch) // 2} if it was centred)"
        )
    if not options:
        return None
    return f"{head}: " + "; ".join(options)


def _round12(x: float) -> str:
    s = f"{x:.11e}"
    return "0" if float(s) == 0.0 else s  # -0.0 and 0.0 hash alike


def _as_image_size(value: Any, *, source: str, field_name: str = "image_size") -> tuple[int, int]:
    fix = "image_size is (width, height) of one eye in pixels, both positive integers"
    try:
        arr = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError, OverflowError):
        raise calibration_error(source, field_name, f"{field_name} is {value!r}", fix) from None
    if arr.size != 2 or not np.all(np.isfinite(arr)) or np.any(arr != np.round(arr)):
        raise calibration_error(source, field_name, f"{field_name} is {value!r}", fix)
    w, h = int(arr[0]), int(arr[1])
    if w <= 0 or h <= 0:
        raise calibration_error(source, field_name, f"{field_name} is {w}x{h}, not positive", fix)
    if min(w, h) < MIN_IMAGE_PX or max(w, h) > MAX_IMAGE_PX:
        raise calibration_error(
            source, field_name,
            f"{field_name} is {w}x{h}, outside the possible {MIN_IMAGE_PX} to {MAX_IMAGE_PX} px per side",
            fix,
        )
    return (w, h)
