"""Every way a robot can fail to load ends in one clear evtele error.

Clear means: an :class:`EvteleError` subclass, a one-line message that names the
input (the path, the robot or the offending joint), says what went wrong and
what to do, and no raw text of the C++ parser on the terminal.

(The command-line check -- that ``evtele`` prints the message without a
traceback -- waits for the CLI.)
"""

from __future__ import annotations

from pathlib import Path

import pytest

from evtele.errors import EvteleError, RobotLoadError, UnsupportedRobotError
from evtele.robot import load_robot

_INERTIAL = (
    '<inertial><mass value="1"/>'
    '<inertia ixx="0.1" ixy="0" ixz="0" iyy="0.1" iyz="0" izz="0.1"/></inertial>'
)


_AXIS_AND_LIMIT = '<axis xyz="0 0 1"/><limit lower="-1" upper="1" effort="2.5" velocity="1"/>'


def _urdf(tmp_path: Path, stem: str, body: str) -> Path:
    path = tmp_path / f"{stem}.urdf"
    path.write_text(f'<?xml version="1.0"?>\n<robot name="{stem}">\n{body}\n</robot>\n')
    return path


def _one_joint(joint_name: str, joint_type: str, extra: str = "") -> str:
    return (
        f'<link name="base"/><link name="link1">{_INERTIAL}</link>'
        f'<joint name="{joint_name}" type="{joint_type}">'
        f'<parent link="base"/><child link="link1"/>{extra}</joint>'
    )


def _assert_clear(err: BaseException, *names: str) -> str:
    """The common shape of a clear message; returns the message."""
    assert isinstance(err, EvteleError)
    msg = str(err)
    assert msg and "\n" not in msg, f"message is not one line: {msg!r}"
    assert "Traceback" not in msg
    for name in names:
        assert name in msg, f"message does not name {name!r}: {msg!r}"
    return msg


def _assert_terminal_clean(capfd: pytest.CaptureFixture[str]) -> None:
    """Nothing reached the process's stdout/stderr (urdfdom writes to fd 2 directly)."""
    out, err = capfd.readouterr()
    assert out == "" and err == "", f"raw output reached the terminal: {(out + err)[:300]!r}"


# ------------------------------------------------------------ out of scope
def test_floating_joint_in_urdf_is_unsupported_and_names_the_joint(tmp_path, capfd):
    # Pinocchio maps a URDF "floating" joint to a free-flyer (nq=7, nv=6).
    path = _urdf(tmp_path, "floater", _one_joint("float_j", "floating"))
    with pytest.raises(UnsupportedRobotError) as info:
        load_robot(path)
    msg = _assert_clear(info.value, "floater", "float_j")
    assert "free-flyer" in msg.lower() or "FreeFlyer" in msg
    _assert_terminal_clean(capfd)


def test_legged_robot_with_free_flyer_root_is_unsupported():
    # example-robot-data loads solo12 with a free-flyer root joint.
    with pytest.raises(UnsupportedRobotError) as info:
        load_robot("solo12")
    _assert_clear(info.value, "solo12", "root_joint")


def test_continuous_joint_in_urdf_is_unsupported(tmp_path):
    extra = '<axis xyz="0 0 1"/>'
    path = _urdf(tmp_path, "spinner", _one_joint("wheel_j", "continuous", extra))
    with pytest.raises(UnsupportedRobotError) as info:
        load_robot(path)
    msg = _assert_clear(info.value, "spinner", "wheel_j")
    assert "nq=2" in msg and "nv=1" in msg  # the reason, not just "unsupported"


def test_continuous_double_pendulum_from_example_robot_data_is_unsupported():
    with pytest.raises(UnsupportedRobotError) as info:
        load_robot("double_pendulum_continuous")
    _assert_clear(info.value, "double_pendulum_continuous", "joint1")


# ---------------------------------------------------------- cannot load
def test_missing_urdf_file(tmp_path):
    path = tmp_path / "nowhere" / "arm.urdf"
    with pytest.raises(RobotLoadError) as info:
        load_robot(path)
    msg = _assert_clear(info.value, str(path))
    assert "does not exist" in msg


def test_unknown_robot_name():
    with pytest.raises(RobotLoadError) as info:
        load_robot("no_such_robot_xyz")
    msg = _assert_clear(info.value, "no_such_robot_xyz")
    assert "two_link_arm" in msg  # points to what does exist


def test_file_that_is_not_urdf(tmp_path):
    path = tmp_path / "notes.urdf"
    path.write_text("hello, I am not a robot\n")
    with pytest.raises(RobotLoadError) as info:
        load_robot(path)
    _assert_clear(info.value, str(path), "<robot>")


def test_malformed_xml_reports_where(tmp_path, capfd):
    path = tmp_path / "truncated.urdf"
    path.write_text('<?xml version="1.0"?>\n<robot name="truncated">\n  <link name="a"\n')
    with pytest.raises(RobotLoadError) as info:
        load_robot(path)
    msg = _assert_clear(info.value, str(path))
    assert "XML" in msg and "line 3" in msg, msg
    _assert_terminal_clean(capfd)


@pytest.mark.parametrize(
    ("stem", "body", "reason"),
    [
        (
            "dangling",
            _one_joint("bad_j", "revolute", _AXIS_AND_LIMIT).replace(
                '<child link="link1"/>', '<child link="ghost"/>'
            ),
            "ghost",
        ),
        ("no_limits", _one_joint("bad_j", "revolute", '<axis xyz="0 0 1"/>'), "bad_j"),
        ("odd_type", _one_joint("bad_j", "wobbly"), "wobbly"),
    ],
    ids=["child-link-missing", "revolute-without-limit", "unknown-joint-type"],
)
def test_robot_xml_with_broken_joint_says_what_is_broken(tmp_path, capfd, stem, body, reason):
    path = _urdf(tmp_path, stem, body)
    with pytest.raises(RobotLoadError) as info:
        load_robot(path)
    _assert_clear(info.value, str(path), reason)
    assert info.value.__cause__ is not None  # the parser's error is chained, not lost
    _assert_terminal_clean(capfd)


def test_valid_urdf_still_loads_quietly(tmp_path, capfd):
    path = _urdf(tmp_path, "tiny", _one_joint("j1", "revolute", _AXIS_AND_LIMIT))
    robot = load_robot(path)
    assert (robot.nq, robot.nv, robot.name) == (1, 1, "tiny")
    assert robot.u_max.tolist() == [2.5]
    _assert_terminal_clean(capfd)
