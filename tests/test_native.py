"""The C++ loop over knots (evtele.native) gives the Python loop's numbers bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

from evtele import native
from evtele.control.dynamics import TrajectoryDynamics
from evtele.robot import load_robot


def _loop_or_skip() -> None:
    if native.rollout_loop() is None:
        reason = native.status()
        if "EVTELE_NATIVE=0" in reason or "FileNotFoundError" in reason:
            pytest.skip(f"the C++ loop is not available here: {reason}")
        pytest.fail(f"the C++ loop failed to build or load: {reason}")


def _pair(robot) -> tuple[TrajectoryDynamics, TrajectoryDynamics]:
    """Two workspaces of ``robot``: one on the C++ loop, one forced onto the Python loop."""
    fast, slow = TrajectoryDynamics(robot), TrajectoryDynamics(robot)
    slow._native_loop = False
    assert fast._native() is not None and slow._native() is None
    return fast, slow


@pytest.mark.parametrize("name", ["two_link_arm", "ur5", "panda"])
@pytest.mark.parametrize("mode", ["plain", "jacobians", "gaps"])
def test_c_loop_equals_python_loop_bit_for_bit(name, mode) -> None:
    _loop_or_skip()
    robot = load_robot(name)
    fast, slow = _pair(robot)
    rng = np.random.default_rng(7)
    T, nx, nu = 300, robot.nx, robot.nu
    # a joint-space PD law with noise on every gain: finite on every robot, every knot different
    nq = nx - nu
    F = 0.1 * rng.standard_normal((T, nu, nx))
    F[:, :, :nq] -= 5.0 * np.eye(nu)
    F[:, :, nq:] -= 1.0 * np.eye(nu)
    r = 0.5 * rng.standard_normal((T, nu))
    x0 = 0.3 * rng.standard_normal(nx)
    gaps = 1e-3 * rng.standard_normal((T + 1, nx))
    out = {}
    for label, td in (("c", fast), ("py", slow)):
        xs, us = np.zeros((T + 1, nx)), np.zeros((T, nu))
        Fx, Fu = np.zeros((T, nx, nx)), np.zeros((T, nx, nu))
        jac = (Fx, Fu) if mode != "plain" else (None, None)
        g = (gaps, 0.5) if mode == "gaps" else (None, 0.0)
        ok = td.rollout(x0, F, r, xs, us, *jac, *g)
        out[label] = (ok, xs, us, Fx, Fu)
    assert out["c"][0] == out["py"][0]
    assert np.isfinite(out["py"][1]).all()  # a trajectory worth comparing
    for a, b in zip(out["c"][1:], out["py"][1:], strict=True):
        assert a.tobytes() == b.tobytes()


def test_c_loop_reports_divergence_like_the_python_loop() -> None:
    _loop_or_skip()
    fast, slow = _pair(load_robot("two_link_arm"))
    T = 50
    for td in (fast, slow):
        xs, us = np.zeros((T + 1, 4)), np.zeros((T, 2))
        assert not td.rollout(np.zeros(4), np.zeros((T, 2, 4)), np.full((T, 2), np.nan), xs, us)


def test_without_the_c_loop_rollouts_keep_the_python_loop(monkeypatch) -> None:
    monkeypatch.setattr(native, "_state", {})
    monkeypatch.setenv("EVTELE_NATIVE", "0")
    assert native.rollout_loop() is None
    assert "EVTELE_NATIVE=0" in native.status()
    td = TrajectoryDynamics(load_robot("two_link_arm"))
    assert td._native() is None
    T = 20
    xs, us = np.zeros((T + 1, 4)), np.zeros((T, 2))
    assert td.rollout(np.zeros(4), np.zeros((T, 2, 4)), np.full((T, 2), 0.1), xs, us)
    assert np.isfinite(xs).all() and not np.array_equal(xs[-1], xs[0])


def test_a_refused_call_falls_back_to_the_python_loop() -> None:
    """The C++ loop checks that the table's Pinocchio buffers are its Data's; if not, the
    rollout runs in Python (same numbers) and the workspace stops asking it."""
    _loop_or_skip()
    robot = load_robot("two_link_arm")
    fast, slow = _pair(robot)
    other = robot.model.createData()
    real = fast._native_loop

    def wrong_data(model, data, *rest):
        return real(model, other, *rest)  # a Data whose buffers the table does not hold

    fast._native_loop = wrong_data
    T = 30
    out = []
    for td in (fast, slow):
        xs, us = np.zeros((T + 1, 4)), np.zeros((T, 2))
        assert td.rollout(np.zeros(4), np.zeros((T, 2, 4)), np.full((T, 2), 0.1), xs, us)
        out.append(xs.tobytes() + us.tobytes())
    assert out[0] == out[1]
    assert fast._native_loop is False


def _ekf_pair(robot):
    """Two predictors of ``robot``: one on the C++ time update, one on the numba kernel."""
    from evtele.estimation.ekf import ExtendedKalmanFilter

    Q = 1e-4 * np.eye(robot.nx)
    fast, slow = ExtendedKalmanFilter(robot, None, Q), ExtendedKalmanFilter(robot, None, Q)
    slow._native = False
    return fast, slow


@pytest.mark.parametrize("name", ["two_link_arm", "ur5", "panda"])
def test_c_ekf_time_update_equals_the_numba_kernel_bit_for_bit(name) -> None:
    _loop_or_skip()
    from evtele.estimation.belief import Gaussian

    robot = load_robot(name)
    fast, slow = _ekf_pair(robot)
    rng = np.random.default_rng(3)
    for k in range(40):
        M = rng.standard_normal((robot.nx, robot.nx))
        b = Gaussian(0.5 * rng.standard_normal(robot.nx), 0.01 * M @ M.T, k)
        u = rng.standard_normal(robot.nu)
        a, c = fast.predict(b, u), slow.predict(b, u)
        assert a.mean.tobytes() == c.mean.tobytes() and a.cov.tobytes() == c.cov.tobytes()
        assert a.k == c.k == k + 1
    assert fast._native not in (None, False)  # the C++ path was taken


def test_a_refused_ekf_call_falls_back_to_the_numba_kernel() -> None:
    """A wrong-sized array makes the C++ time update refuse before it computes; the
    predictor then gives the kernel's numbers and stops asking it."""
    _loop_or_skip()
    from evtele.estimation.belief import Gaussian

    fast, slow = _ekf_pair(load_robot("two_link_arm"))
    fast.predict(Gaussian(np.zeros(4), np.eye(4), 0), np.zeros(2))
    fast._T = np.empty((3, 3))  # the scratch of another size: refused
    b = Gaussian(np.array([0.1, -0.2, 0.3, 0.05]), 0.02 * np.eye(4), 5)
    u = np.array([0.4, -0.1])
    a, c = fast.predict(b, u), slow.predict(b, u)
    assert a.mean.tobytes() == c.mean.tobytes() and a.cov.tobytes() == c.cov.tobytes()
    assert fast._native is False
