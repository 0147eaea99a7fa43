"""Every calibration reader, on files written in the test from a known rig, and their error messages."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from flowkit.calib import (
    CalibrationWarning,
    CameraInfoFields,
    StereoCalibration,
    from_camera_info,
    load_calibration,
    load_flowkit_json,
    load_opencv,
    load_ros_camera_info_pair,
    load_sksurgery,
)
from flowkit.errors import CalibrationError

from .rigs import make_rig

SCHEMA = Path(__file__).resolve().parents[2] / "schemas" / "calibration.schema.json"


def assert_same_rig(got: StereoCalibration, want: StereoCalibration, *, atol: float = 1e-12) -> None:
    for name in ("K1", "K2", "R", "T", "T_world_cam"):
        np.testing.assert_allclose(getattr(got, name), getattr(want, name), atol=atol, err_msg=name)
    for name in ("D1", "D2"):
        np.testing.assert_allclose(getattr(got, name), getattr(want, name), atol=1e-12, err_msg=name)
    assert got.image_size == want.image_size


# --------------------------------------------------------------------------- OpenCV FileStorage


def write_opencv(
    path: Path,
    calib: StereoCalibration,
    *,
    names: dict[str, str] | None = None,
    size: str = "image_size",
    T_scale: float = 1.0,
    units: str | None = None,
) -> Path:
    """Write ``calib`` the way a stereoCalibrate script does, with cv2.FileStorage."""
    names = {"K1": "K1", "D1": "D1", "K2": "K2", "D2": "D2", "R": "R", "T": "T", **(names or {})}
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write(names["K1"], calib.K1)
    fs.write(names["D1"], calib.D1.reshape(1, -1))
    fs.write(names["K2"], calib.K2)
    fs.write(names["D2"], calib.D2.reshape(1, -1))
    fs.write(names["R"], calib.R)
    fs.write(names["T"], calib.T.reshape(3, 1) * T_scale)
    if size == "image_size":
        fs.startWriteStruct("image_size", cv2.FileNode_SEQ)
        fs.write("", calib.image_size[0])
        fs.write("", calib.image_size[1])
        fs.endWriteStruct()
    else:
        wk, hk = size.split(",")
        fs.write(wk, calib.image_size[0])
        fs.write(hk, calib.image_size[1])
    if units is not None:
        fs.write("T_units", units)
    fs.release()
    return path


@pytest.mark.parametrize("suffix", [".yaml", ".xml"])
def test_opencv_filestorage_round_trip(tmp_path: Path, rig: StereoCalibration, suffix: str) -> None:
    path = write_opencv(tmp_path / f"stereo{suffix}", rig)
    if suffix == ".yaml":
        assert path.read_text().startswith("%YAML")
    for loader in (load_opencv, load_calibration):
        got = loader(path)
        assert_same_rig(got, rig)
        assert got.source == str(path)


def test_opencv_alternative_key_names_and_size_pair(tmp_path: Path, rig: StereoCalibration) -> None:
    names = {"K1": "M1", "D1": "distCoeffs1", "K2": "cameraMatrix2", "D2": "dist_coeffs_right"}
    path = write_opencv(tmp_path / "calib.yml", rig, names=names, size="image_width,image_height")
    assert_same_rig(load_calibration(path), rig)
    path = write_opencv(tmp_path / "calib2.xml", rig, names={"K1": "camera_matrix_left"}, size="width,height")
    assert_same_rig(load_calibration(path), rig)


def test_opencv_millimetres_are_converted(tmp_path: Path, rig: StereoCalibration) -> None:
    path = write_opencv(tmp_path / "mm.yaml", rig, T_scale=1000.0, units="mm")
    got = load_calibration(path)
    np.testing.assert_allclose(got.T, rig.T, rtol=1e-12)
    # Without the units key the same file is implausible and the message says what to do.
    path = write_opencv(tmp_path / "mm_no_units.yaml", rig.scaled(*rig.image_size), T_scale=1000.0)
    with pytest.raises(CalibrationError) as e:
        load_calibration(path)
    assert f"({path}: T)" in str(e.value) and "millimetres" in str(e.value)


def test_opencv_unknown_units(tmp_path: Path, rig: StereoCalibration) -> None:
    path = write_opencv(tmp_path / "in.yaml", rig, units="inches")
    with pytest.raises(CalibrationError, match=r"\(.*in\.yaml: T_units\).*m, cm, mm"):
        load_opencv(path)


def test_opencv_missing_key_lists_accepted_names(tmp_path: Path, rig: StereoCalibration) -> None:
    path = tmp_path / "partial.yaml"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("K1", rig.K1)
    fs.release()
    with pytest.raises(CalibrationError) as e:
        load_calibration(path)
    msg = str(e.value)
    assert f"({path}: D1)" in msg and "distCoeffs1" in msg and "dist_coeffs_left" in msg


def test_opencv_missing_image_size(tmp_path: Path, rig: StereoCalibration) -> None:
    path = write_opencv(tmp_path / "nosize.yaml", rig, size="rms,nframes")  # keys accepted and not read
    with pytest.raises(CalibrationError) as e:
        load_opencv(path)
    assert f"({path}: image_size)" in str(e.value) and "image_width" in str(e.value)


def test_plain_yaml_with_opencv_keys(tmp_path: Path, rig: StereoCalibration) -> None:
    data = {
        "K1": rig.K1.tolist(),
        "D1": rig.D1.tolist(),
        "K2": rig.K2.tolist(),
        "D2": rig.D2.tolist(),
        "R": rig.R.tolist(),
        "T": (rig.T * 1000).tolist(),
        "units": "mm",
        "image_size": list(rig.image_size),
    }
    path = tmp_path / "plain.yaml"
    path.write_text(yaml.safe_dump(data))
    assert_same_rig(load_calibration(path), rig)


@pytest.mark.parametrize(
    "name, text",
    [
        ("broken.yaml", "%YAML:1.0\n---\nK1: !!opencv-matrix\n   rows: 3\n   cols: [3\n"),
        ("broken.xml", '<?xml version="1.0"?>\n<opencv_storage>\n<K1 type_id="opencv-matrix"><rows>3\n'),
    ],
)
def test_malformed_opencv_file(tmp_path: Path, name: str, text: str) -> None:
    path = tmp_path / name
    path.write_text(text)
    with pytest.raises(CalibrationError) as e:
        load_calibration(path)
    assert f"({path}: line " in str(e.value) and "malformed OpenCV FileStorage" in str(e.value)


# --------------------------------------------------------------------------- ROS camera_info


def ros_pair(calib: StereoCalibration) -> tuple[dict, dict]:
    """camera_info dicts for ``calib``, made as ROS camera_calibration does (stereoRectify, alpha=0)."""
    R1, R2, P1, P2, *_ = cv2.stereoRectify(
        calib.K1,
        calib.D1,
        calib.K2,
        calib.D2,
        calib.image_size,
        calib.R,
        calib.T,
        flags=cv2.CALIB_ZERO_DISPARITY,
        alpha=0.0,
    )

    def info(name: str, K, D, R, P) -> dict:
        return {
            "image_width": calib.image_size[0],
            "image_height": calib.image_size[1],
            "camera_name": name,
            "camera_matrix": {"rows": 3, "cols": 3, "data": K.reshape(-1).tolist()},
            "distortion_model": "plumb_bob",
            "distortion_coefficients": {"rows": 1, "cols": len(D), "data": D.tolist()},
            "rectification_matrix": {"rows": 3, "cols": 3, "data": R.reshape(-1).tolist()},
            "projection_matrix": {"rows": 3, "cols": 4, "data": P.reshape(-1).tolist()},
        }

    return info("left", calib.K1, calib.D1, R1, P1), info("right", calib.K2, calib.D2, R2, P2)


def write_ros_pair(
    folder: Path, calib: StereoCalibration, *, left_name: str = "left.yaml", right_name: str = "right.yaml"
) -> tuple[Path, Path]:
    left, right = ros_pair(calib)
    lp, rp = folder / left_name, folder / right_name
    lp.parent.mkdir(parents=True, exist_ok=True)
    rp.parent.mkdir(parents=True, exist_ok=True)
    lp.write_text(yaml.safe_dump(left, sort_keys=False))
    rp.write_text(yaml.safe_dump(right, sort_keys=False))
    return lp, rp


def test_ros_pair_recovers_R_and_T(tmp_path: Path, rig: StereoCalibration) -> None:
    lp, rp = write_ros_pair(tmp_path, rig)
    got = load_ros_camera_info_pair(lp, rp)
    np.testing.assert_allclose(got.R, rig.R, atol=1e-6)
    np.testing.assert_allclose(got.T, rig.T, atol=1e-6 * rig.baseline_m)
    np.testing.assert_array_equal(got.K1, rig.K1)
    np.testing.assert_array_equal(got.D2, rig.D2)
    assert str(lp) in got.source and str(rp) in got.source


def test_ros_pair_sibling_detection(tmp_path: Path, rig: StereoCalibration) -> None:
    lp, _ = write_ros_pair(tmp_path, rig, left_name="cam_Left.yaml", right_name="cam_Right.yaml")
    np.testing.assert_allclose(load_calibration(lp).T, rig.T, atol=1e-9)
    lp, _ = write_ros_pair(
        tmp_path, rig, left_name="left/camera_info.yaml", right_name="right/camera_info.yaml"
    )
    np.testing.assert_allclose(load_calibration(lp).T, rig.T, atol=1e-9)
    _, rp = write_ros_pair(tmp_path, rig)
    with pytest.raises(CalibrationError, match=r"looks like the right camera_info.*right_path"):
        load_calibration(rp)
    lp, rp = write_ros_pair(tmp_path, rig, left_name="a.yaml", right_name="b.yaml")
    with pytest.raises(CalibrationError, match="right_path"):
        load_calibration(lp)
    np.testing.assert_allclose(load_calibration(lp, right_path=rp).T, rig.T, atol=1e-9)


def test_ros_pair_missing_right_file_is_named(tmp_path: Path, rig: StereoCalibration) -> None:
    lp, rp = write_ros_pair(tmp_path, rig)
    rp.unlink()
    with pytest.raises(CalibrationError) as e:
        load_calibration(lp)
    assert f"({rp}: <file>)" in str(e.value) and "not found" in str(e.value)


def test_ros_missing_key_is_named(tmp_path: Path, rig: StereoCalibration) -> None:
    lp, rp = write_ros_pair(tmp_path, rig)
    right = yaml.safe_load(rp.read_text())
    del right["projection_matrix"]
    rp.write_text(yaml.safe_dump(right))
    with pytest.raises(CalibrationError, match=rf"\({rp}: projection_matrix\)"):
        load_calibration(lp)


def _infos(calib: StereoCalibration, **right_overrides) -> tuple[CameraInfoFields, CameraInfoFields]:
    left, right = ros_pair(calib)

    def fields(d: dict, source: str, **kw) -> CameraInfoFields:
        values = {
            "width": d["image_width"],
            "height": d["image_height"],
            "K": np.reshape(d["camera_matrix"]["data"], (3, 3)),
            "D": np.array(d["distortion_coefficients"]["data"]),
            "R": np.reshape(d["rectification_matrix"]["data"], (3, 3)),
            "P": np.reshape(d["projection_matrix"]["data"], (3, 4)),
            "distortion_model": d["distortion_model"],
            "source": source,
        }
        values.update(kw)
        return CameraInfoFields(**values)

    return fields(left, "rec.mcap:/left/camera_info"), fields(
        right, "rec.mcap:/right/camera_info", **right_overrides
    )


def test_from_camera_info_recovers_R_and_T(rig: StereoCalibration) -> None:
    got = from_camera_info(*_infos(rig))
    np.testing.assert_allclose(got.R, rig.R, atol=1e-6)
    np.testing.assert_allclose(got.T, rig.T, atol=1e-6 * rig.baseline_m)
    assert got.image_size == rig.image_size


def test_from_camera_info_errors(rig: StereoCalibration) -> None:
    with pytest.raises(CalibrationError) as e:
        from_camera_info(*_infos(rig, distortion_model="equidistant"))
    assert "(rec.mcap:/right/camera_info: distortion_model)" in str(e.value)
    assert "not supported yet" in str(e.value)
    with pytest.raises(CalibrationError, match="right camera_info is 640x480 but left"):
        from_camera_info(*_infos(rig, width=640, height=480))
    P = np.hstack([rig.K2, np.zeros((3, 1))])
    with pytest.raises(
        CalibrationError, match=r"\(rec\.mcap:/right/camera_info: projection_matrix\).*baseline"
    ):
        from_camera_info(*_infos(rig, P=P))
    with pytest.raises(
        CalibrationError, match=r"not a rotation.*\(rec\.mcap:/right/camera_info: rectification_matrix\)"
    ):
        from_camera_info(*_infos(rig, R=np.eye(3) * 2))


# --------------------------------------------------------------------------- flowkit JSON


def test_flowkit_json_round_trip(tmp_path: Path) -> None:
    T_world_cam = np.eye(4)
    T_world_cam[:3, :3], _ = cv2.Rodrigues(np.array([0.1, 0.2, -0.3]))
    T_world_cam[:3, 3] = [0.01, 0.02, 0.3]
    rig = make_rig(T_world_cam=T_world_cam, D2=np.array([0.01, -0.02, 0.0, 0.0, 0.001, 0.0, 0.0, 0.0]))
    path = rig.save(tmp_path / "sub" / "calib.json")
    assert not [p for p in path.parent.iterdir() if p.name != "calib.json"]  # no temp file left behind
    for loader in (load_flowkit_json, load_calibration):
        got = loader(path)
        assert_same_rig(got, rig, atol=0.0)  # JSON keeps float64 exactly
        assert got.fingerprint() == rig.fingerprint()
        assert got.source == str(path)


def test_flowkit_json_matches_schema(rig: StereoCalibration) -> None:
    jsonschema = pytest.importorskip("jsonschema")
    schema = json.loads(SCHEMA.read_text())
    jsonschema.Draft202012Validator.check_schema(schema)
    validator = jsonschema.Draft202012Validator(schema)
    assert list(validator.iter_errors(rig.to_dict())) == []
    bad = rig.to_dict()
    del bad["T_m"]
    assert [e.validator for e in validator.iter_errors(bad)] == ["required"]
    bad = rig.to_dict()
    bad["left"]["D"] = [0.1, 0.2, 0.3]
    assert list(validator.iter_errors(bad))


def test_flowkit_json_in_yaml_is_accepted(tmp_path: Path, rig: StereoCalibration) -> None:
    path = tmp_path / "calib.yaml"
    path.write_text(yaml.safe_dump(rig.to_dict()))
    assert_same_rig(load_calibration(path), rig, atol=0.0)


# --------------------------------------------------------------------------- file-level errors


@pytest.mark.parametrize("name", ["nope.json", "nope.yaml", "nope.xml", "nope.mcap"])
def test_missing_file_is_named(tmp_path: Path, name: str) -> None:
    path = tmp_path / name
    with pytest.raises(CalibrationError) as e:
        load_calibration(path)
    assert f"({path}: <file>)" in str(e.value) and "not found" in str(e.value)


def test_malformed_json_names_file_and_line(tmp_path: Path) -> None:
    path = tmp_path / "calib.json"
    path.write_text('{"format": "flowkit.stereo_calibration",\n "version": 1,,\n}')
    with pytest.raises(CalibrationError) as e:
        load_calibration(path)
    assert f"({path}: line 2 column" in str(e.value) and "malformed JSON" in str(e.value)


def test_malformed_yaml_names_file_and_line(tmp_path: Path) -> None:
    path = tmp_path / "left.yaml"
    path.write_text("image_width: 320\ncamera_matrix: {rows: 3, data: [1, 2\n")
    with pytest.raises(CalibrationError) as e:
        load_calibration(path)
    assert f"({path}: line" in str(e.value) and "malformed YAML" in str(e.value)


def test_unrecognised_yaml_and_extension(tmp_path: Path) -> None:
    path = tmp_path / "other.yaml"
    path.write_text("foo: 1\n")
    with pytest.raises(CalibrationError, match=r"cannot tell which calibration format"):
        load_calibration(path)
    path = tmp_path / "calib.txt"
    path.write_text("1 2 3")
    with pytest.raises(CalibrationError, match=r"calib\.txt: <file>\).*\.json"):
        load_calibration(path)


def test_validation_errors_name_the_loaded_file(tmp_path: Path, rig: StereoCalibration) -> None:
    d = rig.to_dict()
    d["left"]["K"][0][0] = -300.0
    path = tmp_path / "bad_focal.json"
    path.write_text(json.dumps(d))
    with pytest.raises(CalibrationError, match=rf"focal length must be positive.*\({path}: K1\)"):
        load_calibration(path)


def test_unknown_opencv_keys_name_the_nearest(tmp_path: Path, rig: StereoCalibration) -> None:
    path = write_opencv(tmp_path / "typo.yaml", rig, names={"D2": "distCoeff2"})
    with pytest.raises(CalibrationError, match=r"unknown key 'distCoeff2' \(did you mean 'distCoeffs2'\?\) "
                                               r"\(.*typo.yaml: distCoeff2\)"):
        load_calibration(path)
    # what stereoCalibrate/stereoRectify scripts save beside K/D/R/T is accepted and not used
    fs = cv2.FileStorage(str(tmp_path / "full.yaml"), cv2.FILE_STORAGE_WRITE)
    for name in ("K1", "D1", "K2", "D2", "R", "T"):
        fs.write(name, getattr(rig, name))
    fs.write("image_size", np.array(rig.image_size, dtype=np.float64))
    for name in ("E", "F", "R1", "R2", "P1", "P2", "Q"):
        fs.write(name, np.eye(3))
    fs.write("rms", 0.31)
    fs.release()
    assert_same_rig(load_calibration(tmp_path / "full.yaml"), rig)


def test_unknown_ros_keys_name_the_nearest(tmp_path: Path, rig: StereoCalibration) -> None:
    lp, rp = write_ros_pair(tmp_path, rig)
    left = yaml.safe_load(lp.read_text())
    left["camera_matirx"] = left.pop("camera_matrix")
    lp.write_text(yaml.safe_dump(left))
    with pytest.raises(CalibrationError, match=r"unknown key 'camera_matirx' \(did you mean 'camera_matrix'\?\)"):
        load_ros_camera_info_pair(lp, rp)


@pytest.mark.parametrize(("name", "text", "field"), [
    ("big.yaml", "%YAML:1.0\nK1: !!opencv-matrix\n   rows: 1\n   cols: 1\n   dt: d\n   data: [ 1" + "0" * 400 + " ]\n",
     None),
    ("big.json", '{"format": "flowkit.stereo_calibration", "version": 1, "image_size": [1' + "0" * 5000 + ", 2]}",
     "<file>"),
    ("big_plain.yaml", "K1: [[1" + "0" * 5000 + ", 0, 1], [0, 1, 1], [0, 0, 1]]\n", "<file>"),
    ("empty.xml", ('<?xml version="1.0"?>\n<opencv_storage>\n<K1 type_id="opencv-matrix"><rows>0</rows><cols>0</cols>'
                   "<dt>d</dt><data></data></K1>\n</opencv_storage>\n"), None),
])
def test_out_of_range_values_and_empty_matrices_are_calibration_errors(tmp_path: Path, name: str, text: str,
                                                                      field: str | None) -> None:
    """1e400-sized integers (OverflowError) and an empty OpenCV matrix (ValueError) used to be tracebacks."""
    (tmp_path / name).write_text(text)
    with pytest.raises(CalibrationError) as e:
        load_calibration(tmp_path / name)
    assert str(tmp_path / name) in str(e.value)
    if field is not None:
        assert f"{name}: {field})" in str(e.value)


# --------------------------------------------------------------------------- scikit-surgery text files


def write_sksurgery(folder: Path, calib: StereoCalibration, *, prefix: str = "calib.", l2r_name: str = "l2r.txt",
                    l2r_layout: str = "4x4") -> Path:
    """Write ``calib`` as scikit-surgery's StereoCalibrationData.save_data does: np.savetxt, fmt %.8f, T in mm."""
    folder.mkdir(parents=True, exist_ok=True)
    for eye, K, D in (("left", calib.K1, calib.D1), ("right", calib.K2, calib.D2)):
        np.savetxt(folder / f"{prefix}{eye}.intrinsics.txt", K, fmt="%.8f")
        np.savetxt(folder / f"{prefix}{eye}.distortion.txt", D.reshape(1, -1), fmt="%.8f")
    t_mm = calib.T * 1000.0
    if l2r_layout == "4x4":
        m = np.eye(4)
        m[:3, :3], m[:3, 3] = calib.R, t_mm
    else:  # SmartLiver's 4x3: the rotation's rows, then the translation
        m = np.vstack([calib.R, t_mm])
    np.savetxt(folder / f"{prefix}{l2r_name}", m, fmt="%.8f")
    np.savetxt(folder / f"{prefix}essential.txt", np.eye(3), fmt="%.8f")  # written beside, not read
    return folder


def test_sksurgery_folder_known_answer(tmp_path: Path, rig: StereoCalibration) -> None:
    folder = write_sksurgery(tmp_path / "calib", rig)
    with pytest.warns(CalibrationWarning, match=r"calib\.\*\.txt gives no image size; using 320x240 from the test"):
        got = load_calibration(folder, default_image_size=(320, 240), default_image_size_from="the test")
    assert got.baseline_m == pytest.approx(np.linalg.norm([-0.0045, 0.0002, -0.0001]), abs=1e-10)
    assert_same_rig(got, rig, atol=1e-8)
    assert got.source == str(folder / "calib.*.txt")
    # One of the files picks the same set; the warning goes to ``warn`` when given.
    seen: list[str] = []
    got = load_calibration(folder / "calib.l2r.txt", default_image_size=(320, 240), warn=seen.append)
    assert_same_rig(got, rig, atol=1e-8)
    assert len(seen) == 1 and "no image size" in seen[0]


def test_sksurgery_name_variants_and_smartliver_layout(tmp_path: Path, rig: StereoCalibration) -> None:
    folder = write_sksurgery(tmp_path / "a", rig, prefix="", l2r_name="stereo-extrinsics.txt", l2r_layout="4x3")
    got = load_sksurgery(folder, default_image_size=(320, 240), warn=lambda _: None)
    assert_same_rig(got, rig, atol=1e-8)
    # Two calibrations in one folder: the folder is ambiguous, a file is not.
    write_sksurgery(tmp_path / "b", rig, prefix="old.")
    write_sksurgery(tmp_path / "b", rig.scaled(*rig.image_size), prefix="new.")
    with pytest.raises(CalibrationError, match=r"several scikit-surgery calibrations \(prefixes 'new', 'old'\)"):
        load_calibration(tmp_path / "b", default_image_size=(320, 240))
    got = load_calibration(tmp_path / "b" / "new.left.intrinsics.txt", default_image_size=(320, 240),
                           warn=lambda _: None)
    assert got.source.endswith("new.*.txt")


def test_sksurgery_errors_name_the_file(tmp_path: Path, rig: StereoCalibration) -> None:
    folder = write_sksurgery(tmp_path / "c", rig)
    with pytest.raises(CalibrationError) as e:
        load_calibration(folder)  # no size in the files, none given
    assert "(" + str(folder / "calib.*.txt") + ": image_size)" in str(e.value)
    assert "flowkit extract takes it from the recording" in str(e.value)
    (folder / "calib.right.distortion.txt").unlink()
    with pytest.raises(CalibrationError, match=r"missing the right distortion \(1xN\) file .*calib\.right\.distortion\.txt"):
        load_calibration(folder, default_image_size=(320, 240))
    folder = write_sksurgery(tmp_path / "d", rig)
    np.savetxt(folder / "calib.left.intrinsics.txt", np.eye(2))
    with pytest.raises(CalibrationError, match=r"2x2 matrix but must be 3x3 \(.*calib\.left\.intrinsics\.txt: <file>\)"):
        load_calibration(folder, default_image_size=(320, 240))
    folder = write_sksurgery(tmp_path / "e", rig)
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = rig.R, rig.T  # metres where scikit-surgery writes millimetres
    np.savetxt(folder / "calib.l2r.txt", m)
    with pytest.raises(CalibrationError, match=r"millimetres.*calib\.l2r\.txt: translation\); was it written in metres"):
        load_calibration(folder, default_image_size=(320, 240))
    (tmp_path / "f").mkdir()
    with pytest.raises(CalibrationError, match="no scikit-surgery calibration files in this folder"):
        load_calibration(tmp_path / "f")


# --------------------------------------------------------------------------- M_l/M_r keys, missing size


def test_opencv_M_l_M_r_keys(tmp_path: Path, rig: StereoCalibration) -> None:
    names = {"K1": "M_l", "D1": "D_l", "K2": "M_r", "D2": "D_r"}
    for suffix in (".yaml", ".xml"):
        path = write_opencv(tmp_path / f"mlr{suffix}", rig, names=names)
        assert_same_rig(load_calibration(path), rig)


def test_opencv_missing_image_size_taken_from_the_caller_with_a_warning(tmp_path: Path, rig: StereoCalibration) -> None:
    path = write_opencv(tmp_path / "nosize.yaml", rig, size="rms,nframes")
    seen: list[str] = []
    got = load_calibration(path, default_image_size=(320, 240), default_image_size_from="the recording ep0",
                           warn=seen.append)
    assert_same_rig(got, rig)
    assert seen == [(f"{path} gives no image size; using 320x240 from the recording ep0. If the calibration was "
                     "made at another resolution, pass --calibration-scale / --calibration-crop (docs/calibration.md)")]
    seen.clear()
    write_opencv(tmp_path / "withsize.yaml", rig)
    load_calibration(tmp_path / "withsize.yaml", default_image_size=(640, 480), warn=seen.append)
    assert seen == []  # the file's own size wins, silently
