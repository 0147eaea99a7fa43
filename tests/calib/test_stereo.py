"""StereoCalibration: validation messages, image-size checks, fingerprint, scaling, JSON form."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from flowkit.calib import StereoCalibration
from flowkit.errors import CalibrationError

from .rigs import make_rig, project, scene_points


def _raises(match_field: str, **overrides) -> str:
    """Build a rig from ``calib.yaml`` with ``overrides``; assert it fails naming the file and field."""
    with pytest.raises(CalibrationError) as e:
        make_rig(source="calib.yaml", **overrides)
    msg = str(e.value)
    assert f"(calib.yaml: {match_field})" in msg, msg
    return msg


def test_valid_rig_is_stored_read_only_float64(rig: StereoCalibration) -> None:
    assert rig.K1.dtype == np.float64 and rig.T.shape == (3,)
    assert rig.baseline_m == pytest.approx(np.sqrt(0.0045**2 + 0.0002**2 + 0.0001**2))
    np.testing.assert_array_equal(rig.T_world_cam, np.eye(4))
    with pytest.raises(ValueError):
        rig.K1[0, 0] = 1.0  # frozen means frozen, arrays included
    with pytest.raises(AttributeError):
        rig.T = np.zeros(3)  # type: ignore[misc]


def test_flat_ros_style_matrices_are_reshaped() -> None:
    calib = make_rig(K1=[300.0, 0, 160, 0, 300, 120, 0, 0, 1], T=[[-0.004], [0.0], [0.0]])
    assert calib.K1.shape == (3, 3) and calib.K1[1, 2] == 120.0
    assert calib.T.shape == (3,)


@pytest.mark.parametrize("fx, fy", [(0.0, 300.0), (300.0, -1.0)])
def test_non_positive_focal_length(fx: float, fy: float) -> None:
    msg = _raises("K2", K2=np.array([[fx, 0, 160], [0, fy, 120], [0, 0, 1.0]]))
    assert "focal length must be positive" in msg


def test_nan_anywhere() -> None:
    K = np.array([[300.0, 0, 160], [0, np.nan, 120], [0, 0, 1]])
    assert "NaN" in _raises("K1", K1=K)
    assert "NaN" in _raises("D1", D1=[0.1, np.inf, 0, 0])
    assert "NaN" in _raises("T", T=[np.nan, 0.0, 0.0])


def test_bad_shapes_and_lengths() -> None:
    assert "shape" in _raises("K1", K1=np.eye(4))
    assert "OpenCV accepts" in _raises("D2", D2=[0.1, 0.2, 0.3])
    assert "must be (3,)" in _raises("T", T=[-0.004, 0.0])
    assert "not an intrinsics matrix" in _raises(
        "K1", K1=np.array([[300.0, 0, 160], [0, 300, 120], [0, 1, 1]])
    )


def test_non_positive_image_size() -> None:
    assert "0x240" in _raises("image_size", image_size=(0, 240))
    _raises("image_size", image_size=(320,))


def test_R_not_a_rotation() -> None:
    msg = _raises("R", R=np.eye(3) * 1.01)
    assert "not a rotation" in msg
    msg = _raises("R", R=np.diag([1.0, 1.0, -1.0]))
    assert "reflection" in msg
    R, _ = cv2.Rodrigues(np.array([0.01, 0.02, 0.03]))
    _raises("R", R=R + 1e-5)  # just over the 1e-6 tolerance
    make_rig(R=R + 1e-8)  # rounding in a text file is fine


def test_zero_baseline() -> None:
    assert "baseline |T| is 0" in _raises("T", T=[0.0, 0.0, 0.0])


def test_baseline_larger_than_half_a_metre_suggests_millimetres() -> None:
    msg = _raises("T", T=[-0.6, 0.0, 0.0])
    assert "0.6 m" in msg and "millimetres" in msg
    make_rig(T=[-0.45, 0.0, 0.0])  # a wide bench rig is still fine


def test_T_world_cam_must_be_rigid() -> None:
    bad = np.eye(4)
    bad[:3, :3] *= 2.0
    assert "not a rotation" in _raises("T_world_cam", T_world_cam=bad)
    bad = np.eye(4)
    bad[3, 0] = 1.0
    assert "last row" in _raises("T_world_cam", T_world_cam=bad)


def test_check_image_size_message() -> None:
    calib = make_rig(source="calib.yaml", image_size=(1280, 1024))
    calib.check_image_size(1280, 1024, what="left video")
    with pytest.raises(CalibrationError) as e:
        calib.check_image_size(640, 480, what="left video")
    assert str(e.value) == (
        "left video is 640x480 but calibration says 1280x1024 (calib.yaml: image_size); "
        "the calibration is 1280x1024, the video 640x480: if the video is a crop of the calibrated image, pass "
        "--calibration-crop X,Y,640,480 with X,Y its top-left corner in the calibrated image (320,272 if it was "
        "centred); if it is a 1280x960 crop of the calibrated image resized by 0.5, pass --calibration-crop "
        "X,Y,1280,960 --calibration-scale 0.5 with X,Y the crop's top-left corner in the calibrated image "
        "(0,32 if it was centred); otherwise recalibrate or pass the calibration that matches this recording"
    )
    with pytest.raises(CalibrationError) as e:
        calib.check_image_size(640, 512, what="right video")  # same aspect: suggest scaling
    assert "the calibration is 1280x1024, the video 640x512: if the video was resized after calibration, " \
        "pass --calibration-scale 0.5 (Python: calibration.scaled_by(0.5))" in str(e.value)
    with pytest.raises(CalibrationError) as e:
        calib.check_image_size(800, 600, what="left video")  # a plain crop
    assert "--calibration-crop X,Y,800,600 with X,Y its top-left corner in the calibrated image " \
        "(240,212 if it was centred)" in str(e.value)
    with pytest.raises(CalibrationError) as e:
        calib.check_image_size(2000, 600, what="left video")  # wider than the calibration: no hint fits
    assert "--calibration" not in str(e.value) and "recalibrate" in str(e.value)


def test_fingerprint_known_value_and_sensitivity(rig: StereoCalibration) -> None:
    fp = rig.fingerprint()
    # Pinned so that a change to the hashing (which invalidates every cache) is deliberate.
    assert fp == "2513dc7f4fb3e74c73e8fb1a2e9da55b2e6dcdbd0f4e5f77b61078c0063550a0"
    assert make_rig(source="elsewhere.json").fingerprint() == fp  # source is not content
    assert make_rig(D1=[-0.12, 0.03, 0.0008, -0.0005]).fingerprint() == fp  # k3 = 0 dropped
    assert make_rig(D1=[-0.12, 0.03, 0.0008, -0.0005, 0, 0, 0, 0]).fingerprint() == fp
    K1 = rig.K1.copy()
    K1[0, 2] += 1e-6
    assert make_rig(K1=K1).fingerprint() != fp
    assert make_rig(image_size=(321, 240)).fingerprint() != fp
    assert make_rig(T=rig.T * (1 + 1e-15)).fingerprint() == fp  # below 12 significant digits


def test_scaled_matches_projection_at_the_new_resolution(rig: StereoCalibration) -> None:
    half = rig.scaled(160, 120)
    assert half.image_size == (160, 120)
    assert half.K1[0, 0] == pytest.approx(150.0) and half.K1[1, 1] == pytest.approx(151.0)
    assert half.K1[0, 2] == pytest.approx((158.3 + 0.5) * 0.5 - 0.5)
    np.testing.assert_array_equal(half.R, rig.R)
    np.testing.assert_array_equal(half.D2, rig.D2)
    X = scene_points(10)
    uv_full_l, uv_full_r = project(rig, X)
    uv_half_l, uv_half_r = project(half, X)
    # A pixel centre u at full resolution is at (u + 0.5) * s - 0.5 after cv2.resize.
    np.testing.assert_allclose(uv_half_l, (uv_full_l + 0.5) * 0.5 - 0.5, atol=1e-9)
    np.testing.assert_allclose(uv_half_r, (uv_full_r + 0.5) * 0.5 - 0.5, atol=1e-9)
    with pytest.raises(CalibrationError, match="scaled"):
        rig.scaled(0, 120)


def test_to_dict_from_dict_round_trip(rig: StereoCalibration) -> None:
    d = rig.to_dict()
    assert d["format"] == "flowkit.stereo_calibration" and d["version"] == 1
    back = StereoCalibration.from_dict(d, source="x.json")
    for name in ("K1", "D1", "K2", "D2", "R", "T", "T_world_cam"):
        np.testing.assert_array_equal(getattr(back, name), getattr(rig, name))
    assert back.image_size == rig.image_size and back.source == "x.json"


def test_from_dict_errors_name_the_key(rig: StereoCalibration) -> None:
    d = rig.to_dict()
    del d["right"]["D"]
    with pytest.raises(CalibrationError, match=r"\(x\.json: right\.D\)"):
        StereoCalibration.from_dict(d, source="x.json")
    with pytest.raises(CalibrationError, match=r"\(x\.json: format\)"):
        StereoCalibration.from_dict({**rig.to_dict(), "format": "kalibr"}, source="x.json")
    with pytest.raises(CalibrationError, match=r"\(x\.json: version\)"):
        StereoCalibration.from_dict({**rig.to_dict(), "version": 7}, source="x.json")


def _K(fx: float, cx: float, cy: float, fy: float | None = None) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fx if fy is None else fy, cy], [0.0, 0.0, 1.0]])


@pytest.mark.parametrize(("K", "words"), [
    (_K(300.0, 0.0, 0.0), "principal point (cx, cy) = (0, 0) px is not inside the 320x240 image"),
    (_K(300.0, 400.0, 120.0), "(cx, cy) = (400, 120)"),
    (_K(300.0, 160.0, -5.0), "(cx, cy) = (160, -5)"),
    (_K(0.5, 160.0, 120.0), "fx = 0.5 px is not a possible focal length for a 320x240 image"),
    (_K(300.0, 160.0, 120.0, fy=1e6), "fy = 1e+06 px is not a possible focal length"),
])
def test_impossible_intrinsics_are_refused(K: np.ndarray, words: str) -> None:
    """A principal point at (0, 0) used to pass and give 100 % NaN depth in --pipeline stereo."""
    assert words in _raises("K1", K1=K)


def test_principal_point_off_centre_but_inside_is_fine() -> None:
    make_rig(K1=_K(300.0, 40.0, 200.0))  # a cropped sensor: far from the centre, still in the image


def test_impossible_image_sizes_and_baselines() -> None:
    assert "1x1, outside the possible 16 to 32768 px" in _raises("image_size", image_size=(1, 1))
    assert "8x240" in _raises("image_size", image_size=(8, 240))
    msg = _raises("T", T=[-5e-6, 0.0, 0.0])  # 5 um
    assert "baseline |T| = 0.005 mm is smaller than 0.5 mm" in msg
    make_rig(T=[-0.0008, 0.0, 0.0])  # a 0.8 mm micro-stereo rig is still fine


def test_huge_integers_are_calibration_errors() -> None:
    assert "not numeric" in _raises("T", T=[-(10**400), 0, 0])
    assert "image_size is" in _raises("image_size", image_size=(10**400, 240))


def test_unknown_flowkit_json_keys_name_the_nearest(rig: StereoCalibration) -> None:
    d = rig.to_dict()
    d["T_mm"] = d.pop("T_m")
    with pytest.raises(CalibrationError, match=r"unknown key 'T_mm' \(did you mean 'T_m'\?\) \(c.json: T_mm\)"):
        StereoCalibration.from_dict(d, source="c.json")
    d = rig.to_dict()
    d["left"]["dist"] = d["left"].pop("D")
    with pytest.raises(CalibrationError, match=r"unknown key 'dist' \(valid keys: K, D\) \(c.json: left.dist\)"):
        StereoCalibration.from_dict(d, source="c.json")



def test_rotation_check_refuses_nan() -> None:
    """NaN compared False with the tolerance, so the check alone let a NaN matrix through."""
    from flowkit.calib.stereo import _check_rotation

    with pytest.raises(CalibrationError, match=r"R is not a rotation matrix .* \(calib.yaml: R\)"):
        _check_rotation(np.full((3, 3), np.nan), source="calib.yaml", field_name="R", fix="recalibrate")
