"""Read stereo calibrations from the formats surgical rigs come with (I/O only; no numerics here).

* flowkit JSON (``.json``, ``schemas/calibration.schema.json``) -- :func:`load_flowkit_json`
* OpenCV ``FileStorage`` YAML/XML (``stereoCalibrate`` output) -- :func:`load_opencv`
* a pair of ROS ``camera_info`` YAML files -- :func:`load_ros_camera_info_pair`
* scikit-surgery text files (``*left.intrinsics.txt``, ``*left.distortion.txt``, ..., ``*l2r.txt`` in mm)
  -- :func:`load_sksurgery`
* ``sensor_msgs/CameraInfo`` messages in an ``.mcap`` recording -- via ``flowkit.io.mcap``

:func:`load_calibration` picks the reader from the extension and the content. Key names accepted by
each reader are listed in ``docs/calibration.md``.
"""

from __future__ import annotations

import json
import re
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml

from flowkit.calib.ros import CameraInfoFields
from flowkit.calib.stereo import (
    CALIBRATION_FORMAT,
    MIN_BASELINE_M,
    CalibrationWarning,
    StereoCalibration,
    _check_rotation,
    calibration_error,
    refuse_unknown_keys,
)

# --------------------------------------------------------------------------- OpenCV key names

#: Accepted key names per field, first one preferred (documented in docs/calibration.md).
OPENCV_KEYS: dict[str, tuple[str, ...]] = {
    "K1": ("K1", "M1", "cameraMatrix1", "camera_matrix_left", "left_camera_matrix", "M_l", "K_l"),
    "D1": ("D1", "distCoeffs1", "dist_coeffs_left", "distortion_coefficients_left", "left_dist_coeffs", "D_l"),
    "K2": ("K2", "M2", "cameraMatrix2", "camera_matrix_right", "right_camera_matrix", "M_r", "K_r"),
    "D2": ("D2", "distCoeffs2", "dist_coeffs_right", "distortion_coefficients_right", "right_dist_coeffs", "D_r"),
    "R": ("R", "rotation", "R_right_left"),
    "T": ("T", "translation", "T_right_left"),
    "T_world_cam": ("T_world_cam",),
}
#: Ways to give the image size: one (width, height) key, or a pair of scalar keys.
OPENCV_SIZE_KEYS: tuple[str, ...] = ("image_size", "imageSize", "img_size")
OPENCV_SIZE_PAIRS: tuple[tuple[str, str], ...] = (("image_width", "image_height"), ("width", "height"))
#: Keys naming the unit of ``T`` and the scale that converts it to metres.
OPENCV_UNIT_KEYS: tuple[str, ...] = ("T_units", "units", "unit")
LENGTH_UNITS_TO_M: dict[str, float] = {
    "m": 1.0,
    "metre": 1.0,
    "meter": 1.0,
    "metres": 1.0,
    "meters": 1.0,
    "cm": 1e-2,
    "mm": 1e-3,
    "millimetre": 1e-3,
    "millimeter": 1e-3,
    "millimetres": 1e-3,
    "millimeters": 1e-3,
}

#: Keys ``cv2.stereoCalibrate`` / ``stereoRectify`` scripts commonly save beside the ones flowkit reads;
#: accepted and not used (flowkit computes its own rectification). Any other key is refused.
OPENCV_IGNORED_KEYS: tuple[str, ...] = (
    "R1", "R2", "P1", "P2", "Q", "E", "F", "rms", "rms_error", "reprojection_error", "avg_reprojection_error",
    "calibration_time", "calibrationDate", "nframes", "num_frames", "roi1", "roi2", "validRoi1", "validRoi2",
    "camera_name", "model", "distortion_model", "serial", "format", "version",
)
#: Keys of a ROS camera_info YAML: the ones flowkit reads, then ones it accepts and does not use.
ROS_KEYS: tuple[str, ...] = (
    "image_width", "image_height", "camera_name", "camera_matrix", "distortion_model",
    "distortion_coefficients", "rectification_matrix", "projection_matrix",
)
ROS_IGNORED_KEYS: tuple[str, ...] = ("binning_x", "binning_y", "roi", "header", "frame_id")
ROS_MATRIX_KEYS: tuple[str, ...] = ("rows", "cols", "data")


def _opencv_valid_keys() -> tuple[str, ...]:
    names = [n for names in OPENCV_KEYS.values() for n in names]
    names += [*OPENCV_SIZE_KEYS, *(k for pair in OPENCV_SIZE_PAIRS for k in pair), *OPENCV_UNIT_KEYS]
    return tuple(names)


#: ROS ``distortion_model`` values flowkit can use (both are OpenCV's radial-tangential model).
SUPPORTED_ROS_DISTORTION_MODELS: tuple[str, ...] = ("plumb_bob", "rational_polynomial")


def _require_file(path: Path, what: str) -> Path:
    path = Path(path)
    if not path.exists():
        raise calibration_error(
            str(path),
            "<file>",
            f"{what} not found",
            "check the path (relative paths are from the current directory)",
        )
    if not path.is_file():
        raise calibration_error(
            str(path), "<file>", f"{what} is not a file", "pass the calibration file itself"
        )
    return path


# --------------------------------------------------------------------------- dispatcher


def load_calibration(
    path: Path | str,
    *,
    right_path: Path | str | None = None,
    default_image_size: tuple[int, int] | None = None,
    default_image_size_from: str = "the caller",
    warn: Callable[[str], None] | None = None,
) -> StereoCalibration:
    """Read a stereo calibration in any supported format, detected from extension and content.

    ``.json``: flowkit JSON. ``.xml``: OpenCV FileStorage. ``.yaml``/``.yml``: OpenCV FileStorage if it
    has a ``%YAML`` header or ``opencv-matrix`` nodes or OpenCV key names; a ROS ``camera_info`` file
    otherwise, with ``path`` the left eye and the right eye at ``right_path`` or at the sibling whose name
    has ``left`` swapped for ``right``. ``.mcap``: the left/right ``CameraInfo`` topics of the recording.
    A folder, or a ``.txt`` file: the scikit-surgery text layout (:func:`load_sksurgery`).

    ``default_image_size`` (width, height) px is used by the formats that may lack an image size (OpenCV
    files, scikit-surgery files, which never have one) when the file gives none; ``warn`` then receives a
    message naming the file and ``default_image_size_from`` (e.g. ``"the recording ep0"``). ``warn``
    defaults to ``warnings.warn(..., CalibrationWarning)``. Without ``default_image_size`` a missing size is
    a ``CalibrationError``.
    """
    size_default = _SizeDefault(default_image_size, default_image_size_from, warn)
    if Path(path).is_dir() or (Path(path).suffix.lower() == ".txt" and _sks_role(Path(path).name) is not None):
        return load_sksurgery(path, _size_default=size_default)
    path = _require_file(Path(path), "calibration file")
    suffix = path.suffix.lower()
    if suffix == ".json":
        return load_flowkit_json(path)
    if suffix == ".xml":
        return load_opencv(path, _size_default=size_default)
    if suffix == ".mcap":
        try:
            from flowkit.io.mcap import read_camera_infos  # lazy: pulls in the mcap readers
        except ImportError as exc:
            raise calibration_error(
                str(path),
                "<file>",
                f"cannot read calibration from MCAP ({exc})",
                "install flowkit with the mcap extras, or export the calibration to JSON/YAML",
            ) from None
        left, right = read_camera_infos(path)
        return from_camera_info(left, right)
    if suffix in (".yaml", ".yml"):
        text = _read_text(path)
        if _looks_like_opencv_filestorage(text):
            return load_opencv(path, _size_default=size_default)
        data = _parse_yaml(text, path)
        if isinstance(data, dict) and data.get("format") == CALIBRATION_FORMAT:
            return StereoCalibration.from_dict(data, source=str(path))
        if isinstance(data, dict) and "camera_matrix" in data:
            right = Path(right_path) if right_path is not None else _ros_sibling(path)
            return load_ros_camera_info_pair(path, right)
        if isinstance(data, dict) and _find_key(data, OPENCV_KEYS["K1"]) is not None:
            return load_opencv(path, _size_default=size_default)
        raise calibration_error(
            str(path),
            "<root>",
            "cannot tell which calibration format this YAML is (no OpenCV keys such as K1/M1/cameraMatrix1, "
            "no ROS camera_matrix)",
            "use an OpenCV stereoCalibrate file, a ROS camera_info pair, or flowkit JSON "
            "(see docs/calibration.md)",
        )
    raise calibration_error(
        str(path),
        "<file>",
        f"unknown calibration file extension {path.suffix!r}",
        "use .json (flowkit), .yaml/.yml/.xml (OpenCV or ROS camera_info), .mcap, or a folder of "
        "scikit-surgery .txt files (*left.intrinsics.txt, ..., *l2r.txt)",
    )


class _SizeDefault:
    """The image size to use when a calibration file has none, and where to report that it was used."""

    def __init__(self, size: tuple[int, int] | None, origin: str, warn: Callable[[str], None] | None):
        self.size = None if size is None else (int(size[0]), int(size[1]))
        self.origin = origin
        self.warn = warn

    def take(self, source: str, problem: str, fix: str) -> tuple[int, int]:
        """The default size with a warning naming ``source``, or a ``CalibrationError`` when there is none."""
        if self.size is None:
            raise calibration_error(
                source, "image_size", problem,
                f"{fix} (flowkit extract takes it from the recording, with a warning)",
            )
        w, h = self.size
        message = (
            f"{source} gives no image size; using {w}x{h} from {self.origin}. If the calibration was made "
            "at another resolution, pass --calibration-scale / --calibration-crop (docs/calibration.md)"
        )
        if self.warn is not None:
            self.warn(message)
        else:
            warnings.warn(message, CalibrationWarning, stacklevel=3)
        return self.size


_NO_SIZE_DEFAULT = _SizeDefault(None, "", None)


def _looks_like_opencv_filestorage(text: str) -> bool:
    head = text.lstrip()[:64]
    return head.startswith("%YAML") or "opencv-matrix" in text


_LEFT_RIGHT = re.compile(r"left|right|Left|Right|LEFT|RIGHT")
_SWAP = {"left": "right", "right": "left", "Left": "Right", "Right": "Left", "LEFT": "RIGHT", "RIGHT": "LEFT"}


def _ros_sibling(left: Path) -> Path:
    """The right-eye file next to ``left``: ``left`` -> ``right`` in the file name, else in a folder name."""
    if _LEFT_RIGHT.search(left.name):
        if "left" not in left.name.lower():
            raise calibration_error(
                str(left),
                "<file>",
                "this looks like the right camera_info (its name says right)",
                "pass the left camera_info as the calibration and the right one as right_path",
            )
        return left.with_name(_LEFT_RIGHT.sub(lambda m: _SWAP[m.group(0)], left.name))
    parts = list(left.parts)
    for i in range(len(parts) - 2, -1, -1):
        if parts[i].lower() == "left":
            parts[i] = _SWAP.get(parts[i], "right")
            return Path(*parts)
    raise calibration_error(
        str(left),
        "<file>",
        "a ROS camera_info file describes one camera and the right one was not given",
        "pass right_path= (CLI: --right-calib), or name the files *left*.yaml / *right*.yaml",
    )


# --------------------------------------------------------------------------- flowkit JSON


def load_flowkit_json(path: Path | str) -> StereoCalibration:
    """Read flowkit's calibration JSON (written by ``StereoCalibration.save``).

    Malformed JSON is a ``CalibrationError`` with its line and column; the structure is then checked
    against ``schemas/calibration.schema.json`` by :meth:`StereoCalibration.from_dict` (the field as a JSON
    path, the schema's description of it as the fix), the numbers by ``StereoCalibration`` itself.
    """
    path = _require_file(Path(path), "calibration file")
    text = _read_text(path)
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise calibration_error(
            str(path),
            f"line {exc.lineno} column {exc.colno}",
            f"malformed JSON: {exc.msg}",
            "fix the JSON syntax or re-export with StereoCalibration.save()",
        ) from None
    except (ValueError, RecursionError) as exc:  # an integer beyond the digit limit, nesting too deep
        raise calibration_error(
            str(path), "<file>", f"JSON value out of range ({type(exc).__name__}: {str(exc)[:120]})",
            "fix the value or re-export with StereoCalibration.save()",
        ) from None
    return StereoCalibration.from_dict(data, source=str(path))


# --------------------------------------------------------------------------- OpenCV FileStorage


def load_opencv(
    path: Path | str,
    *,
    default_image_size: tuple[int, int] | None = None,
    default_image_size_from: str = "the caller",
    warn: Callable[[str], None] | None = None,
    _size_default: _SizeDefault | None = None,
) -> StereoCalibration:
    """Read an OpenCV ``FileStorage`` YAML or XML file (``cv2.stereoCalibrate`` outputs).

    Accepted key names are in ``OPENCV_KEYS`` / ``OPENCV_SIZE_KEYS`` / ``OPENCV_SIZE_PAIRS``. ``T`` is in
    metres unless a ``T_units`` (or ``units``) string says ``mm`` or ``cm``. A YAML file without the
    ``%YAML:1.0`` header is read as plain YAML with nested lists. A file without an image size takes
    ``default_image_size`` with a warning, as in :func:`load_calibration`.
    """
    size_default = _size_default or _SizeDefault(default_image_size, default_image_size_from, warn)
    path = _require_file(Path(path), "calibration file")
    text = _read_text(path)
    if path.suffix.lower() == ".xml" or _looks_like_opencv_filestorage(text):
        values = _read_filestorage(path)
    else:
        data = _parse_yaml(text, path)
        if not isinstance(data, dict):
            raise calibration_error(str(path), "<root>", "expected a mapping of key: value", _OPENCV_FIX)
        values = data
    return _calibration_from_opencv_values(values, source=str(path), size_default=size_default)


_OPENCV_FIX = "write it with cv2.FileStorage after cv2.stereoCalibrate (see docs/calibration.md)"


def _read_filestorage(path: Path) -> dict[str, Any]:
    """Every top-level node of a FileStorage file as numpy arrays, numbers or strings."""
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_FORMAT_AUTO)
    except (cv2.error, SystemError) as exc:
        # cv2 sometimes wraps its parse error in a SystemError; the useful text is the cv2.error.
        cause = exc.__cause__ or exc.__context__ or exc
        text = str(cause).strip()
        msg = text.splitlines()[-1].strip() if text else "parse error"
        where = "<file>"
        m = re.search(r"\((\d+)\): (.*?)'?$", msg)  # "... in function '/x/calib.yaml(5): Missing , ...'"
        if m:
            where, msg = f"line {m.group(1)}", m.group(2)
        raise calibration_error(
            str(path), where, f"malformed OpenCV FileStorage file: {msg}", "fix the syntax or re-export it"
        ) from None
    try:
        if not fs.isOpened():
            raise calibration_error(
                str(path),
                "<file>",
                "OpenCV cannot open this FileStorage file",
                "fix the syntax or re-export it",
            )
        root = fs.root()
        if not root.isMap():  # e.g. a file cut after its %YAML header
            raise calibration_error(
                str(path), "<root>", "the OpenCV FileStorage file holds no key: value mapping",
                "fix the syntax or re-export it",
            )
        values: dict[str, Any] = {}
        for name in root.keys():  # noqa: SIM118 (FileNode is not iterable)
            try:
                values[name] = _node_value(root.getNode(name))
            except (cv2.error, ValueError, OverflowError, SystemError) as exc:  # e.g. an empty opencv-matrix
                cause = exc.__cause__ or exc.__context__ or exc
                raise calibration_error(
                    str(path), name, f"{name} cannot be read as a value or matrix ({type(cause).__name__}: "
                    f"{str(cause).strip().splitlines()[-1] if str(cause).strip() else 'no data'})",
                    "give it rows, cols, dt and data (e.g. 3x3 for a camera matrix), or re-export the file",
                ) from None
        return values
    finally:
        fs.release()


def _node_value(node: cv2.FileNode) -> Any:
    if node.isString():
        return node.string()
    if node.isInt():
        return int(node.real())
    if node.isReal():
        return node.real()
    if node.isSeq():
        return [_node_value(node.at(i)) for i in range(node.size())]
    if node.isMap():
        mat = node.mat()
        if mat is not None:
            return np.asarray(mat, dtype=np.float64)
        return {k: _node_value(node.getNode(k)) for k in node.keys()}  # noqa: SIM118
    return None


def _find_key(values: dict[str, Any], names: tuple[str, ...]) -> str | None:
    for name in names:
        if name in values and values[name] is not None:
            return name
    return None


def _matrix_value(value: Any) -> Any:
    """Plain-YAML matrices may be nested lists or ``{rows, cols, data}`` mappings (opencv-matrix style)."""
    if isinstance(value, dict) and "data" in value:
        try:
            arr = np.asarray(value["data"], dtype=np.float64)
            if "rows" in value and "cols" in value:
                arr = arr.reshape(int(value["rows"]), int(value["cols"]))
        except (TypeError, ValueError, OverflowError):
            return value  # StereoCalibration names the field that is not a matrix
        return arr
    return value


def _calibration_from_opencv_values(
    values: dict[str, Any], *, source: str, size_default: _SizeDefault = _NO_SIZE_DEFAULT
) -> StereoCalibration:
    refuse_unknown_keys(values, _opencv_valid_keys(), source=source, where="", fix=_OPENCV_FIX,
                        ignored=OPENCV_IGNORED_KEYS)
    found: dict[str, Any] = {}
    for field_name, names in OPENCV_KEYS.items():
        key = _find_key(values, names)
        if key is None:
            if field_name == "T_world_cam":
                continue
            raise calibration_error(
                source,
                field_name,
                f"missing {field_name} (accepted key names: {', '.join(names)})",
                _OPENCV_FIX,
            )
        found[field_name] = _matrix_value(values[key])

    found["image_size"] = _opencv_image_size(values, source=source, size_default=size_default)

    unit_key = _find_key(values, OPENCV_UNIT_KEYS)
    if unit_key is not None:
        unit = str(values[unit_key]).strip().lower()
        if unit not in LENGTH_UNITS_TO_M:
            raise calibration_error(
                source,
                unit_key,
                f"{unit_key} is {values[unit_key]!r}",
                f"{unit_key} must be one of m, cm, mm (the unit of T)",
            )
        try:
            found["T"] = np.asarray(found["T"], dtype=np.float64) * LENGTH_UNITS_TO_M[unit]
        except (TypeError, ValueError, OverflowError):
            pass  # StereoCalibration names the non-numeric field
        if "T_world_cam" in found:
            try:
                T_wc = np.array(found["T_world_cam"], dtype=np.float64).reshape(4, 4)
                T_wc[:3, 3] *= LENGTH_UNITS_TO_M[unit]
                found["T_world_cam"] = T_wc
            except (TypeError, ValueError, OverflowError):
                pass
    return StereoCalibration(source=source, **found)


def _opencv_image_size(values: dict[str, Any], *, source: str, size_default: _SizeDefault) -> Any:
    key = _find_key(values, OPENCV_SIZE_KEYS)
    if key is not None:
        return _matrix_value(values[key])
    for wk, hk in OPENCV_SIZE_PAIRS:
        if wk in values and hk in values:
            return (values[wk], values[hk])
    accepted = ", ".join(OPENCV_SIZE_KEYS) + " or " + " or ".join(f"({w}, {h})" for w, h in OPENCV_SIZE_PAIRS)
    return size_default.take(
        source,
        f"missing image size (accepted key names: {accepted})",
        "add image_size: [width, height] of one eye in pixels",
    )


# --------------------------------------------------------------------------- ROS camera_info


def load_ros_camera_info_pair(left: Path | str, right: Path | str) -> StereoCalibration:
    """Read a stereo pair from two ROS ``camera_info`` YAML files (``camera_calibration`` output).

    Each file has ``image_width``, ``image_height``, ``camera_matrix.data`` (3x3),
    ``distortion_model``, ``distortion_coefficients.data``, ``rectification_matrix.data`` (3x3) and
    ``projection_matrix.data`` (3x4). ``R``, ``T`` are derived as in :func:`from_camera_info`.
    """
    return from_camera_info(_read_ros_camera_info(Path(left)), _read_ros_camera_info(Path(right)))


_ROS_FIX = "a ROS camera_info YAML (from camera_calibration / camera_info_manager) has this key"


def _read_ros_camera_info(path: Path) -> CameraInfoFields:
    path = _require_file(path, "camera_info file")
    data = _parse_yaml(_read_text(path), path)
    src = str(path)
    if not isinstance(data, dict):
        raise calibration_error(src, "<root>", "expected a camera_info mapping", _ROS_FIX)
    refuse_unknown_keys(data, ROS_KEYS, source=src, where="", fix=_ROS_FIX, ignored=ROS_IGNORED_KEYS)
    for key in ("camera_matrix", "distortion_coefficients", "rectification_matrix", "projection_matrix"):
        if isinstance(data.get(key), dict):
            refuse_unknown_keys(data[key], ROS_MATRIX_KEYS, source=src, where=f"{key}.", fix=_ROS_FIX)

    def need(key: str) -> Any:
        if key not in data or data[key] is None:
            raise calibration_error(src, key, f"missing key {key!r}", _ROS_FIX)
        return data[key]

    def matrix(key: str, shape: tuple[int, ...]) -> np.ndarray:
        node = need(key)
        raw = node.get("data") if isinstance(node, dict) else node
        if raw is None:
            raise calibration_error(src, f"{key}.data", f"missing key '{key}.data'", _ROS_FIX)
        try:
            arr = np.asarray(raw, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError, OverflowError):
            raise calibration_error(src, f"{key}.data", f"{key}.data is not numeric", _ROS_FIX) from None
        n = int(np.prod(shape))
        if shape and arr.size != n:
            raise calibration_error(
                src, f"{key}.data", f"{key}.data has {arr.size} values but must have {n}", _ROS_FIX
            )
        return arr.reshape(shape) if shape else arr

    def integer(key: str) -> int:
        value = need(key)
        if not isinstance(value, int) or isinstance(value, bool):
            raise calibration_error(src, key, f"{key} is {value!r}, not an integer", _ROS_FIX)
        return value

    return CameraInfoFields(
        width=integer("image_width"),
        height=integer("image_height"),
        K=matrix("camera_matrix", (3, 3)),
        D=matrix("distortion_coefficients", ()),
        R=matrix("rectification_matrix", (3, 3)),
        P=matrix("projection_matrix", (3, 4)),
        distortion_model=str(data.get("distortion_model") or "plumb_bob"),
        frame_id=str(data.get("camera_name") or ""),
        source=src,
    )


def from_camera_info(left: CameraInfoFields, right: CameraInfoFields) -> StereoCalibration:
    """A stereo calibration from the left and right ``CameraInfo`` of a calibrated pair.

    With ``x_rect_l = R1 @ x_l``, ``x_rect_r = R2 @ x_r`` and the rectified right centre offset
    ``t = (P2[0,3]/P2[0,0], P2[1,3]/P2[1,1], 0)`` (``x_rect_r = x_rect_l + t``, ROS ``Tx = -fx' * B``):
    ``R = R2^T @ R1`` and ``T = R2^T @ t`` (left-to-right, metres). A non-zero ``P1[:, 3]`` is
    subtracted from ``t``.
    """
    for info, eye in ((left, "left"), (right, "right")):
        model = info.distortion_model
        if model in ("equidistant", "fisheye", "kannala_brandt"):
            raise calibration_error(
                info.source,
                "distortion_model",
                f"{eye} distortion_model {model!r} (fisheye) is not supported yet",
                "recalibrate with plumb_bob or rational_polynomial, or rectify the video beforehand",
            )
        if model not in SUPPORTED_ROS_DISTORTION_MODELS:
            raise calibration_error(
                info.source,
                "distortion_model",
                f"{eye} distortion_model {model!r} is unknown",
                f"use one of {', '.join(SUPPORTED_ROS_DISTORTION_MODELS)}",
            )
    if (left.width, left.height) != (right.width, right.height):
        raise calibration_error(
            right.source,
            "image_width/image_height",
            f"right camera_info is {right.width}x{right.height} but left ({left.source}) is "
            f"{left.width}x{left.height}",
            "pass the camera_info pair of one stereo camera, calibrated at one resolution",
        )

    mats: dict[str, dict[str, np.ndarray]] = {}
    for info, eye in ((left, "left"), (right, "right")):
        mats[eye] = {}
        for name, shape in (("K", (3, 3)), ("R", (3, 3)), ("P", (3, 4))):
            field_name = {"K": "camera_matrix", "R": "rectification_matrix", "P": "projection_matrix"}[name]
            try:
                arr = np.asarray(getattr(info, name), dtype=np.float64).reshape(shape)
            except (TypeError, ValueError, OverflowError):
                raise calibration_error(
                    info.source, field_name, f"{eye} {field_name} is not a {shape} numeric matrix", _ROS_FIX
                ) from None
            if not np.all(np.isfinite(arr)):
                raise calibration_error(
                    info.source, field_name, f"{eye} {field_name} contains NaN or inf", "recalibrate"
                )
            mats[eye][name] = arr
        _check_rotation(
            mats[eye]["R"],
            source=info.source,
            field_name="rectification_matrix",
            fix="rectification_matrix must be the 3x3 rotation R from stereo calibration",
        )
        P = mats[eye]["P"]
        if not (P[0, 0] > 0 and P[1, 1] > 0):
            raise calibration_error(
                info.source,
                "projection_matrix",
                f"{eye} projection_matrix has non-positive focal length ({P[0, 0]:g}, {P[1, 1]:g})",
                "recalibrate the stereo pair",
            )

    P1, P2 = mats["left"]["P"], mats["right"]["P"]
    t = np.array(
        [
            P2[0, 3] / P2[0, 0] - P1[0, 3] / P1[0, 0],
            P2[1, 3] / P2[1, 1] - P1[1, 3] / P1[1, 1],
            0.0,
        ]
    )
    if not np.any(t):
        raise calibration_error(
            right.source,
            "projection_matrix",
            "right projection_matrix has P[0,3] = P[1,3] = 0, so the baseline is unknown",
            "this camera_info pair was not stereo-calibrated; run a stereo calibration "
            "(camera_calibration with both cameras) so that P[0,3] = -fx * baseline",
        )
    R1, R2 = mats["left"]["R"], mats["right"]["R"]
    R = R2.T @ R1
    T = R2.T @ t
    return StereoCalibration(
        K1=mats["left"]["K"],
        D1=np.asarray(left.D, dtype=np.float64).reshape(-1),
        K2=mats["right"]["K"],
        D2=np.asarray(right.D, dtype=np.float64).reshape(-1),
        image_size=(left.width, left.height),
        R=R,
        T=T,
        source=f"{left.source} + {right.source}",
    )


# --------------------------------------------------------------------------- scikit-surgery text files

#: File-name patterns of scikit-surgery's stereo calibration output (``sksurgerycalibration``'s
#: ``StereoCalibrationData.save_data``: ``<prefix>.left.intrinsics.txt`` ... ``<prefix>.l2r.txt``), matched
#: case-insensitively; ``left_intrinsics.txt``, ``stereo-extrinsics.txt`` and the like are accepted too.
SKSURGERY_FILES: dict[str, re.Pattern[str]] = {
    "K1": re.compile(r"^(?P<prefix>.*?)left[._-]?intrinsics\.txt$", re.IGNORECASE),
    "D1": re.compile(r"^(?P<prefix>.*?)left[._-]?distortion\.txt$", re.IGNORECASE),
    "K2": re.compile(r"^(?P<prefix>.*?)right[._-]?intrinsics\.txt$", re.IGNORECASE),
    "D2": re.compile(r"^(?P<prefix>.*?)right[._-]?distortion\.txt$", re.IGNORECASE),
    "l2r": re.compile(r"^(?P<prefix>.*?)(?:l2r|stereo[._-]?extrinsics)\.txt$", re.IGNORECASE),
}
_SKS_WHAT = {
    "K1": "left intrinsics (3x3)", "D1": "left distortion (1xN)", "K2": "right intrinsics (3x3)",
    "D2": "right distortion (1xN)", "l2r": "left-to-right transform (4x4, mm)",
}
_SKS_EXAMPLE = {
    "K1": "left.intrinsics.txt", "D1": "left.distortion.txt", "K2": "right.intrinsics.txt",
    "D2": "right.distortion.txt", "l2r": "l2r.txt",
}
#: scikit-surgery measures the calibration pattern, hence the l2r translation, in millimetres.
SKSURGERY_T_TO_M = 1e-3


def _sks_role(name: str) -> tuple[str, str] | None:
    """(role, prefix) of a scikit-surgery file name, the prefix without its trailing separator."""
    for role, pattern in SKSURGERY_FILES.items():
        m = pattern.match(name)
        if m:
            return role, m.group("prefix").rstrip("._-")
    return None


def load_sksurgery(
    path: Path | str,
    *,
    default_image_size: tuple[int, int] | None = None,
    default_image_size_from: str = "the caller",
    warn: Callable[[str], None] | None = None,
    _size_default: _SizeDefault | None = None,
) -> StereoCalibration:
    """Read the scikit-surgery text layout: plain ``np.savetxt`` matrices, one per file.

    ``path`` is the folder holding ``<prefix>.left.intrinsics.txt`` (3x3), ``<prefix>.left.distortion.txt``
    (1xN), the same two for the right eye, and ``<prefix>.l2r.txt``: the 4x4 left-to-right rigid transform
    ``x_right = l2r @ [x_left; 1]`` with its translation in **millimetres** (converted to metres here); or
    any one of those files, whose prefix then picks the set when a folder holds several. ``l2r`` may also
    be 3x4 ``[R | t]`` or SmartLiver's 4x3 (``R`` over a row ``t``); ``stereo-extrinsics.txt`` is accepted
    as its name. These files carry no image size: ``default_image_size`` is used, with a warning (see
    :func:`load_calibration`), and without it the size is a ``CalibrationError``.
    """
    size_default = _size_default or _SizeDefault(default_image_size, default_image_size_from, warn)
    path = Path(path)
    if not path.exists():
        raise calibration_error(
            str(path), "<file>", "scikit-surgery calibration not found",
            "pass the folder holding *left.intrinsics.txt, *left.distortion.txt, *right.*, *l2r.txt, or one "
            "of these files",
        )
    folder = path if path.is_dir() else path.parent
    want_prefix: str | None = None
    if path.is_file():
        role = _sks_role(path.name)
        if role is None:
            raise calibration_error(
                str(path), "<file>",
                "this .txt file is not part of a scikit-surgery calibration (expected a name ending in "
                "left.intrinsics.txt, left.distortion.txt, right.intrinsics.txt, right.distortion.txt or l2r.txt)",
                "pass the calibration folder, or one of those files",
            )
        want_prefix = role[1]
    groups: dict[str, dict[str, list[Path]]] = {}
    try:
        entries = sorted(folder.iterdir())
    except OSError as exc:
        raise calibration_error(str(folder), "<folder>", f"cannot list: {exc.strerror}", "check permissions") from None
    for entry in entries:
        role = _sks_role(entry.name)
        if role is not None and entry.is_file():
            groups.setdefault(role[1], {}).setdefault(role[0], []).append(entry)
    if want_prefix is None:
        if not groups:
            raise calibration_error(
                str(folder), "<folder>", "no scikit-surgery calibration files in this folder "
                "(*left.intrinsics.txt, *left.distortion.txt, *right.intrinsics.txt, *right.distortion.txt, "
                "*l2r.txt)",
                "pass the calibration file itself, or the folder that holds these files",
            )
        if len(groups) > 1:
            names = ", ".join(repr(p or "(none)") for p in sorted(groups))
            raise calibration_error(
                str(folder), "<folder>", f"this folder holds several scikit-surgery calibrations (prefixes {names})",
                "pass one of its files, e.g. <prefix>.l2r.txt, to pick one",
            )
        want_prefix = next(iter(groups))
    group = groups.get(want_prefix, {})
    label = f"{want_prefix}." if want_prefix else ""
    source = str(folder / f"{label}*.txt")
    files: dict[str, Path] = {}
    for role in SKSURGERY_FILES:
        found = group.get(role, [])
        if not found:
            raise calibration_error(
                source, role, f"missing the {_SKS_WHAT[role]} file",
                f"add {label}{_SKS_EXAMPLE[role]} next to the other files (scikit-surgery's np.savetxt output)",
            )
        if len(found) > 1:
            raise calibration_error(
                source, role, f"several {_SKS_WHAT[role]} files: {', '.join(p.name for p in found)}",
                "keep one of them",
            )
        files[role] = found[0]

    K1 = _sks_matrix(files["K1"], (3, 3))
    K2 = _sks_matrix(files["K2"], (3, 3))
    D1 = _sks_matrix(files["D1"], None).reshape(-1)
    D2 = _sks_matrix(files["D2"], None).reshape(-1)
    R, t_mm = _sks_l2r(files["l2r"])
    baseline_mm = float(np.linalg.norm(t_mm))
    if 0.0 < baseline_mm * SKSURGERY_T_TO_M < MIN_BASELINE_M:
        raise calibration_error(
            str(files["l2r"]), "translation",
            f"the left-to-right translation is {baseline_mm:g} long, and scikit-surgery files are in "
            f"millimetres: a {baseline_mm:g} mm baseline is smaller than any stereo endoscope's",
            "was it written in metres? multiply the translation by 1000",
        )
    image_size = size_default.take(
        source,
        "scikit-surgery calibration files carry no image size",
        "pass default_image_size=(width, height) of one eye, or save the calibration as flowkit JSON "
        "with StereoCalibration.save()",
    )
    return StereoCalibration(
        K1=K1, D1=D1, K2=K2, D2=D2, image_size=image_size, R=R, T=t_mm * SKSURGERY_T_TO_M, source=source
    )


def _sks_matrix(path: Path, shape: tuple[int, int] | None) -> np.ndarray:
    """One ``np.savetxt`` matrix; ``CalibrationError`` naming the file when it is not numeric or of ``shape``."""
    text = _read_text(path)
    try:
        arr = np.loadtxt(text.splitlines(), dtype=np.float64, ndmin=2)
    except (ValueError, OverflowError) as exc:
        raise calibration_error(
            str(path), "<file>", f"not a whitespace-separated numeric matrix ({str(exc).strip()[:120]})",
            "write it with np.savetxt (one matrix row per line)",
        ) from None
    if shape is not None and arr.shape != shape:
        raise calibration_error(
            str(path), "<file>", f"holds a {arr.shape[0]}x{arr.shape[1] if arr.ndim > 1 else 0} matrix "
            f"but must be {shape[0]}x{shape[1]}",
            "write the 3x3 camera matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] in pixels",
        )
    if not np.all(np.isfinite(arr)):
        raise calibration_error(str(path), "<file>", "contains NaN or inf", "recalibrate")
    return arr


def _sks_l2r(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """``R`` (3, 3) and ``t`` (3,) in mm of a 4x4 ``[[R, t], [0, 1]]``, a 3x4 ``[R | t]`` or a 4x3 ``[R; t]``."""
    m = _sks_matrix(path, None)
    if m.shape == (4, 4):
        if np.max(np.abs(m[3] - (0.0, 0.0, 0.0, 1.0))) > 1e-9:
            raise calibration_error(
                str(path), "<file>", f"last row is {m[3].tolist()}, not [0, 0, 0, 1]",
                "write the 4x4 rigid transform [[R, t], [0, 0, 0, 1]] (t in mm)",
            )
        return m[:3, :3], m[:3, 3]
    if m.shape == (3, 4):
        return m[:, :3], m[:, 3]
    if m.shape == (4, 3):  # SmartLiver: the rotation's three rows, then the translation as a row
        return m[:3], m[3]
    raise calibration_error(
        str(path), "<file>", f"holds a {m.shape[0]}x{m.shape[1]} matrix",
        "write the 4x4 left-to-right transform [[R, t], [0, 0, 0, 1]] with t in mm (3x4 [R | t] and "
        "SmartLiver's 4x3 [R; t] are accepted too)",
    )


# --------------------------------------------------------------------------- shared I/O helpers


def _read_text(path: Path) -> str:
    try:
        return path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise calibration_error(
            str(path),
            "<file>",
            "not a UTF-8 text file",
            "pass the calibration file (JSON, YAML, XML or MCAP)",
        ) from None
    except OSError as exc:
        raise calibration_error(
            str(path), "<file>", f"cannot read: {exc.strerror}", "check permissions"
        ) from None


def _parse_yaml(text: str, path: Path) -> Any:
    try:
        return yaml.safe_load(text)
    except (ValueError, RecursionError, OverflowError) as exc:  # e.g. an integer of 5000 digits
        raise calibration_error(
            str(path), "<file>", f"YAML value out of range ({type(exc).__name__}: {str(exc)[:120]})",
            "fix the value or re-export the file",
        ) from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1} column {mark.column + 1}" if mark is not None else "<file>"
        problem = getattr(exc, "problem", None) or str(exc)
        raise calibration_error(
            str(path), where, f"malformed YAML: {problem}", "fix the YAML syntax or re-export the file"
        ) from None
