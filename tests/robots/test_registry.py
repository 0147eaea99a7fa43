"""Registry by name and static features readable without a simulator."""

from __future__ import annotations

import subprocess
import sys

import pytest

from flowkit.errors import ConfigError
from flowkit.robots import Robot, available_robots, get_robot, register_robot, robot_features
from flowkit.robots.registry import _ROBOTS


def test_builtin_robots_are_registered():
    assert available_robots() == ["dvrk", "lapsurgie"]


def test_registering_a_taken_name_raises():
    class Dup(Robot):
        name = "dvrk"

    with pytest.raises(ConfigError, match="already registered"):
        register_robot(Dup)


def test_register_new_name_then_get_it():
    from flowkit.robots.dvrk import DvrkConfig, DvrkRobot

    class MyDvrk(DvrkRobot):
        name = "my_dvrk_test"
        config_class = DvrkConfig

    try:
        register_robot(MyDvrk)
        assert "my_dvrk_test" in available_robots()
        assert isinstance(get_robot("my_dvrk_test"), MyDvrk)
        with pytest.raises(ConfigError):
            register_robot(MyDvrk)
    finally:
        _ROBOTS.pop("my_dvrk_test", None)


def test_unknown_name_lists_the_known_ones():
    with pytest.raises(ConfigError, match=r"unknown robot 'ur5'.*\['dvrk', 'lapsurgie'\]"):
        get_robot("ur5")


def test_bad_config_field_names_the_fields():
    with pytest.raises(ConfigError, match="control_dt_s"):
        get_robot("dvrk", not_a_field=1)
    with pytest.raises(ConfigError, match="control_dt_s"):
        get_robot("dvrk", control_dt_s=-1.0)


def test_features_static_content():
    f = robot_features("dvrk")
    assert f.arm_names == ("psm1", "psm2")
    psm = f.arm("psm1")
    assert psm.joint_names == ("outer_yaw", "outer_pitch", "insertion", "roll", "wrist_pitch", "wrist_yaw", "jaw")
    assert psm.dof == 7
    assert psm.joints[2].unit == "m" and psm.joints[2].upper == pytest.approx(0.24)
    assert psm.joints[0].lower == pytest.approx(-1.588)
    assert psm.joints[6].lower == pytest.approx(-0.698) and psm.joints[6].upper == pytest.approx(1.396)
    assert f.state_names[0] == "psm1.outer_yaw" and len(f.state_names) == 14
    lap = robot_features("lapsurgie")
    assert lap.arm_names == ("right", "left")
    assert lap.arm("left").dof == 10  # 7 arm + instrument pitch, yaw + jaw
    assert robot_features("dvrk", arms=("psm2",)).arm_names == ("psm2",)
    with pytest.raises(ConfigError, match="arms: \\['psm1', 'psm2'\\]"):
        f.arm("ecm")


def test_features_do_not_import_pybullet():
    code = (
        "import sys\n"
        "from flowkit.robots import robot_features, get_robot\n"
        "f = robot_features('dvrk'); g = robot_features('lapsurgie')\n"
        "r = get_robot('dvrk'); a = r.arm('psm1'); a.move_to(a.tip_pose()); r.camera_pose()\n"
        "assert f.arm_names == ('psm1', 'psm2') and g.arm_names == ('right', 'left')\n"
        "assert 'pybullet' not in sys.modules, 'pybullet was imported'\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
