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


# ------------------------------------------------------------- the Riccati sweep
def _sweep_or_skip():
    _loop_or_skip()
    sweep = native.backward_sweep()
    if sweep is None:
        pytest.fail("the extension has no backward_sweep")
    return sweep


def _sweep_args(rng, T, nx, nu, *, mu=1e-6, gaps=False, tight=True):
    """Arguments of ``backward_sweep`` for a random iLQG problem of ``T`` knots: stable
    Jacobians, positive definite cost Hessians, a terminal value, and (``tight``) a
    torque box that the unconstrained steps leave at many knots."""

    def spd(n, scale):
        a = rng.standard_normal((T, n, n))
        return scale * (np.einsum("tij,tkj->tik", a, a) / n + 0.5 * np.eye(n))

    Fx = np.eye(nx) + 0.05 * rng.standard_normal((T, nx, nx))
    Fu = 0.1 * rng.standard_normal((T, nx, nu))
    lx, lu = rng.standard_normal((T, nx)), rng.standard_normal((T, nu))
    lxx, luu = spd(nx, 1.0), spd(nu, 0.1)
    lux = 0.01 * rng.standard_normal((T, nu, nx))
    Vx, Vxx = np.zeros((T + 1, nx)), np.zeros((T + 1, nx, nx))
    Vx[T] = rng.standard_normal(nx)
    a = rng.standard_normal((nx, nx))
    Vxx[T] = a @ a.T + np.eye(nx)
    us = rng.standard_normal((T, nu))
    half = 0.5 if tight else 1e3
    lohi = np.stack([us.min(axis=0) - half, us.max(axis=0) + half])
    side = rng.integers(-1, 2, size=(T, nu)).astype(np.int8)
    g = 1e-3 * rng.standard_normal((T + 1, nx)) if gaps else np.zeros((T + 1, nx))
    return [
        T - 1, mu, 1e-9, Fx, Fu, lx, lu, lxx, luu, lux, Vx, Vxx,
        np.zeros((T, nu)), np.zeros((T, nu, nx)), us, lohi, True,
        np.zeros(nx), np.zeros(nu), np.zeros((nx, nx)), np.zeros((nu, nu)),
        np.zeros((nu, nx)), np.zeros((nu, nu)), np.zeros((nu, nu)), np.zeros((nx, nx)),
        np.zeros((nx, nu)), np.zeros(nu), np.zeros(2), g, gaps,
        np.zeros((3 * nu + 10, nu)), np.zeros(nu, dtype=np.bool_), 1e-9,
        np.zeros(1, dtype=np.int64), side,
    ]  # fmt: skip


def _both(sweep, args):
    """The C++ and the numba sweep on copies of ``args``: ``(result, arrays)`` of each."""
    from evtele.control import _kernels as kern

    out = []
    for fn in (sweep, kern.backward_sweep):
        a = [x.copy() if isinstance(x, np.ndarray) else x for x in args]
        out.append((tuple(fn(*a)), [x for x in a if isinstance(x, np.ndarray)]))
    return out


@pytest.mark.parametrize(("nx", "nu"), [(4, 2), (12, 6), (14, 7), (6, 3), (24, 12)])
@pytest.mark.parametrize("gaps", [False, True])
def test_c_sweep_equals_the_numba_kernel_bit_for_bit(nx, nu, gaps) -> None:
    """Every output array, the return code and knot, on the shipped robots' sizes (compiled
    as constants) and others; box steps solved in the sweep and knots left to the QP."""
    sweep = _sweep_or_skip()
    rng = np.random.default_rng(100 * nx + nu + int(gaps))
    codes, boxed = set(), 0
    for trial in range(6):
        args = _sweep_args(rng, 40, nx, nu, gaps=gaps, tight=trial > 0)
        (rc, ac), (rn, an) = _both(sweep, args)
        assert rc == rn
        for x, y in zip(ac, an, strict=True):
            assert x.tobytes() == y.tobytes()
        codes.add(rn[0])
        boxed += int(an[-2][0])
    # the cases worth comparing happened: a full sweep, a stop for the QP, box steps
    assert {0, 1} <= codes and boxed > 0


def test_c_sweep_reports_a_hessian_that_is_not_positive_definite() -> None:
    sweep = _sweep_or_skip()
    args = _sweep_args(np.random.default_rng(3), 20, 4, 2, mu=-1e6)
    (rc, ac), (rn, an) = _both(sweep, args)
    assert rc == rn == (2, 19)
    assert all(x.tobytes() == y.tobytes() for x, y in zip(ac, an, strict=True))


def test_a_refused_sweep_falls_back_to_the_numba_kernel() -> None:
    """The solver's sweep: the C++ one; given an array it refuses (checked before it
    computes), the numba kernel, with the same numbers."""
    from evtele.control import _kernels as kern
    from evtele.control.costs import QuadraticCost
    from evtele.control.ilqg import ILQGSolver

    sweep = _sweep_or_skip()
    args = _sweep_args(np.random.default_rng(5), 20, 4, 2)
    bad = list(args)
    bad[3] = np.asfortranarray(args[3])  # Fx not C-contiguous
    with pytest.raises((ValueError, BufferError)):
        sweep(*bad)
    bad = list(args)
    bad[-1] = args[-1].astype(np.int16)  # side of the wrong type
    with pytest.raises(ValueError, match="side"):
        sweep(*bad)
    robot = load_robot("two_link_arm")
    solver = ILQGSolver(robot, QuadraticCost(0.0, [1e-4, 1e-4], 1e4, np.zeros(4)))
    assert solver._sweep() is sweep
    ref = [x.copy() if isinstance(x, np.ndarray) else x for x in args]
    expected = kern.backward_sweep(*ref)
    got = [x.copy() if isinstance(x, np.ndarray) else x for x in args]
    got[3] = np.asfortranarray(got[3])
    assert solver._run_sweep(solver._sweep(), tuple(got)) == expected
    assert solver._sweep() is kern.backward_sweep  # that solver keeps the kernel
    for x, y in zip(got, ref, strict=True):
        if isinstance(x, np.ndarray):
            assert x.tobytes() == y.tobytes()


def test_c_sweep_raises_where_the_numba_kernel_divides_by_zero() -> None:
    """A box step on a Hessian with an infinite diagonal: numba raises ZeroDivisionError
    (its Python error model); the solver's C++ sweep raises it at the same knot."""
    from evtele.control import _kernels as kern
    from evtele.control.costs import QuadraticCost
    from evtele.control.ilqg import ILQGSolver

    sweep = _sweep_or_skip()
    args = _sweep_args(np.random.default_rng(9), 10, 4, 2)
    args[8][-1, 0, 0] = np.inf  # luu of the last knot, the first one swept
    args[14][:] = 0.0  # us
    args[15][:] = [[-1e-12, -1e-12], [1e-12, 1e-12]]  # every step leaves this box
    a = [x.copy() if isinstance(x, np.ndarray) else x for x in args]
    assert tuple(sweep(*a)) == (kern.SWEEP_ZERO_DIVISION, 9)
    with pytest.raises(ZeroDivisionError):
        kern.backward_sweep(*[x.copy() if isinstance(x, np.ndarray) else x for x in args])
    robot = load_robot("two_link_arm")
    solver = ILQGSolver(robot, QuadraticCost(0.0, [1e-4, 1e-4], 1e4, np.zeros(4)))
    with pytest.raises(ZeroDivisionError):
        solver._run_sweep(solver._sweep(), tuple(args))


def test_without_the_extension_the_solver_sweeps_with_the_numba_kernel(monkeypatch) -> None:
    from evtele.control import _kernels as kern
    from evtele.control.costs import QuadraticCost
    from evtele.control.ilqg import ILQGSolver

    monkeypatch.setattr(native, "_state", {})
    monkeypatch.setenv("EVTELE_NATIVE", "0")
    assert native.backward_sweep() is None
    robot = load_robot("two_link_arm")
    solver = ILQGSolver(robot, QuadraticCost(0.0, [1e-4, 1e-4], 1e4, np.zeros(4)))
    assert solver._sweep() is kern.backward_sweep
    res = solver.solve(np.array([0.3, -0.2, 0.0, 0.0]), 50)
    assert np.isfinite(res.cost) and res.iterations > 0


@pytest.mark.parametrize("name", ["two_link_arm", "ur5"])
def test_solves_with_the_c_sweep_equal_those_with_the_numba_kernel(name) -> None:
    """A whole iLQG solve (box steps and ProxSuite's knots on the UR5's torque limits)
    gives the same policy, trajectory and counts with either sweep."""
    from evtele.control.costs import QuadraticCost
    from evtele.control.ilqg import ILQGSolver
    from evtele.sim.task import default_task

    _sweep_or_skip()
    robot = load_robot(name)
    task = default_task(name)
    x0, goal = np.asarray(task.x0), np.asarray(task.x_goal)
    nq = robot.nq
    Q = np.concatenate([np.ones(nq), np.full(robot.nv, 0.01)])
    Qf = np.concatenate([np.full(nq, 1e4), np.full(robot.nv, 1e3)])
    out = []
    for native_sweep in (True, False):
        solver = ILQGSolver(robot, QuadraticCost(Q, np.full(robot.nu, 1e-4), Qf, goal))
        if not native_sweep:
            solver._native_sweep = False
        res = solver.solve(x0, 60)
        out.append(res)
    a, b = out
    assert a.iterations == b.iterations > 0 and a.qp_solves == b.qp_solves
    for x, y in ((a.policy.F, b.policy.F), (a.policy.r, b.policy.r), (a.xs, b.xs)):
        assert x.tobytes() == y.tobytes()
    assert a.cost_history.tobytes() == b.cost_history.tobytes()
