"""Benchmark of evtele's iLQG against Crocoddyl (not a test; ``make bench``).

Problems (the same as tests/test_control_crocoddyl.py, built by
``evtele.control.benchmarks.crocoddyl_problem``):

- arm: the paper's reach, two-link arm, T = 2000, ts = 0.01, no limits,
  against ``crocoddyl.SolverFDDP``;
- ur5: UR5 reach with its URDF torque limits (150/28 Nm), T = 100, against
  ``crocoddyl.SolverBoxFDDP``;
- panda: Panda (7 joints, fingers locked) reach with its URDF torque limits
  (87/12 Nm), T = 200, against ``crocoddyl.SolverBoxFDDP``.

Gravity is set to zero on both sides for the UR5 and the Panda, because
Crocoddyl 3.2.1's FreeFwdDynamics ignores it under pin 4.1.0.

Fairness:

- one thread for both: ``OMP_NUM_THREADS=1`` is set before Crocoddyl is
  imported and the problem's ``nthreads`` is set to 1; numba's threads are
  fixed to 1 (``numba.set_num_threads``); evtele's kernels are serial anyway;
- the same stopping rule for both: stop at the first iteration whose
  relative cost change is below ``TOL_COST_REL`` (evtele: ``tol_cost_rel``,
  its gradient test off). Crocoddyl has no such rule, so an untimed
  calibration runs it for 1, 2, ... iterations from the same guess and finds
  the first ``n`` where the rule holds; the timed runs then run exactly ``n``
  iterations (``th_stop`` tiny). Its ``iter`` counts from 0 when it stops on
  its own test, but equals ``max_iter`` when it runs out; the count used is
  the number of iterations it ran, checked against ``iter``;
- both start from the same zero-torque rollout; solver objects and guesses
  are built outside the timing;
- the repeats are interleaved (evtele, Crocoddyl, evtele, ...; the order
  alternates), and the min and the median over ``--repeat`` runs are
  reported; the per-iteration ratio is evtele's time per iteration over
  Crocoddyl's, from the mins (``*_per_iter_ratio``) and from the medians
  (``*_per_iter_ratio_median``), with the relative difference of the final
  costs (``*_cost_rel_diff``).

Also reported (unless ``--no-extras``): numba compile time (fresh cache, in a
subprocess) and cached load time, ``policy_cost`` at T = 2000, a warm vs a
cold replan, and the closed-loop paper episode. The last line is one JSON
object.
"""

from __future__ import annotations

import os

os.environ["OMP_NUM_THREADS"] = "1"  # before numpy / crocoddyl load their OpenMP runtime
os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import numba  # noqa: E402
import numpy as np  # noqa: E402
import pinocchio as pin  # noqa: E402

from evtele.control import (  # noqa: E402
    ILQGController,
    ILQGSettings,
    ILQGSolver,
    QuadraticCost,
    paper_arm_cost,
    policy_cost,
)
from evtele.control.benchmarks import crocoddyl_problem, replanning_episode  # noqa: E402
from evtele.robot import load_robot  # noqa: E402

TOL_COST_REL = 1e-12
SETTINGS = ILQGSettings(tol_cost_rel=TOL_COST_REL, tol_grad=0.0, max_iterations=200)

X0_ARM = np.array([0.0, np.pi, 0.0, 0.0])
XG_ARM = np.array([np.pi / 2, 0.0, 0.0, 0.0])


def _best(fn, repeat):
    best, out = np.inf, None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def _crocoddyl_runner(solver_cls, problem, T, nu, max_iter=200):
    """Calibrate Crocoddyl's iteration count to the stopping rule; return ``(run, n)``.

    ``run()`` solves from the zero-torque rollout for exactly ``n``
    iterations and returns the solver (built here, outside the timing).
    """
    problem.nthreads = 1
    us0 = [np.zeros(nu)] * T
    xs0 = problem.rollout(us0)
    solver = solver_cls(problem)
    solver.th_stop = 1e-300
    J_prev = None
    n = max_iter
    for m in range(1, max_iter + 1):
        solver.solve(xs0, us0, m, True)
        J = solver.cost
        if J_prev is not None and abs(J_prev - J) / max(abs(J_prev), 1e-300) < TOL_COST_REL:
            n = m
            break
        J_prev = J

    def run():
        solver.solve(xs0, us0, n, True)
        return solver

    return run, n


def _interleaved(f_ev, f_cr, repeat):
    """Run ``f_ev`` and ``f_cr`` alternately; -> ``(t_ev, t_cr, out_ev, out_cr)``."""
    t_ev, t_cr = [], []
    out_ev = out_cr = None
    for i in range(repeat):
        order = ((f_ev, t_ev), (f_cr, t_cr)) if i % 2 == 0 else ((f_cr, t_cr), (f_ev, t_ev))
        for f, acc in order:
            t0 = time.perf_counter()
            o = f()
            acc.append(time.perf_counter() - t0)
            if f is f_ev:
                out_ev = o
            else:
                out_cr = o
    return np.array(t_ev), np.array(t_cr), out_ev, out_cr


def _versus(name, t_ev, it_ev, cost_ev, t_cr, it_cr, cost_cr) -> dict[str, float | int]:
    """JSON fields ``{name}_*``: iterations, min/median times per iteration, ratios, cost diff."""
    mn_ev, md_ev = float(np.min(t_ev)), float(np.median(t_ev))
    mn_cr, md_cr = float(np.min(t_cr)), float(np.median(t_cr))
    return {
        f"{name}_evtele_iterations": it_ev,
        f"{name}_crocoddyl_iterations": it_cr,
        f"{name}_evtele_total_s": mn_ev,
        f"{name}_crocoddyl_total_s": mn_cr,
        f"{name}_evtele_per_iter_ms": 1e3 * mn_ev / it_ev,
        f"{name}_crocoddyl_per_iter_ms": 1e3 * mn_cr / it_cr,
        f"{name}_evtele_per_iter_ms_median": 1e3 * md_ev / it_ev,
        f"{name}_crocoddyl_per_iter_ms_median": 1e3 * md_cr / it_cr,
        f"{name}_per_iter_ratio": (mn_ev / it_ev) / (mn_cr / it_cr),
        f"{name}_per_iter_ratio_median": (md_ev / it_ev) / (md_cr / it_cr),
        f"{name}_total_ratio": mn_ev / mn_cr,
        f"{name}_cost_rel_diff": abs(cost_ev - cost_cr) / abs(cost_cr),
    }


def _compare(name, label, robot, x0, T, Q, R, Qf, xg, with_limits, solver_cls, repeat, out):
    """Solve one problem with both solvers, interleaved; print a line and fill ``out``."""
    cost = QuadraticCost(Q=Q, R=R, Qf=Qf, x_ref=xg)
    ev = ILQGSolver(robot, cost, SETTINGS)
    res = ev.solve(x0, T)  # compiles / warms the caches
    prob = crocoddyl_problem(robot, x0, T, Q, R, Qf, xg, with_limits)
    run_cr, n_cr = _crocoddyl_runner(solver_cls, prob, T, robot.nu)
    s_cr = run_cr()
    if s_cr.iter not in (n_cr, n_cr - 1):
        raise RuntimeError(f"crocoddyl ran iter={s_cr.iter} for max_iter={n_cr}")
    t_ev, t_cr, res, s_cr = _interleaved(lambda: ev.solve(x0, T), run_cr, repeat)
    out.update(_versus(name, t_ev, res.iterations, res.cost, t_cr, n_cr, s_cr.cost))
    if with_limits:
        out[f"{name}_box_knots"] = res.qp_solves
        out[f"{name}_proxsuite_solves"] = res.qp_proxsuite
    tm = res.timings
    box = (
        f", {res.qp_solves} box knots, {res.qp_proxsuite} by ProxSuite in {1e3 * tm.qp_s:.1f} ms"
        if with_limits
        else ""
    )
    print(
        f"{name} T={T}: evtele {res.iterations} it, min {1e3 * np.min(t_ev):.1f} / median "
        f"{1e3 * np.median(t_ev):.1f} ms (forward+jacobians {1e3 * tm.forward_s:.1f}, backward "
        f"{1e3 * tm.backward_s:.1f}, cost derivatives {1e3 * tm.derivatives_s:.1f} ms{box}) | "
        f"crocoddyl {label} {n_cr} it, min {1e3 * np.min(t_cr):.1f} / median "
        f"{1e3 * np.median(t_cr):.1f} ms | per-iteration ratio min "
        f"{out[f'{name}_per_iter_ratio']:.2f}, median {out[f'{name}_per_iter_ratio_median']:.2f} "
        f"| cost {res.cost:.12e} vs {s_cr.cost:.12e} (rel {out[f'{name}_cost_rel_diff']:.1e})",
        flush=True,
    )
    return ev, res


def _compile_time() -> float:
    """Seconds to import and JIT the kernels with an empty numba cache (fresh process)."""
    code = (
        "import time, numpy as np; t=time.perf_counter();"
        "from evtele.robot import load_robot; from evtele.control import ILQGSolver;"
        "r=load_robot('ur5'); from evtele.control import QuadraticCost;"
        "c=QuadraticCost(0.0, np.full(6, 1e-4), 1e4, np.full(12, 1.0));"
        "ILQGSolver(r, c).solve(np.zeros(12), 20);"
        "print(time.perf_counter()-t)"
    )
    with tempfile.TemporaryDirectory() as d:
        env = dict(os.environ, NUMBA_CACHE_DIR=d)
        fresh = subprocess.run(
            [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True
        )
        warm = subprocess.run(
            [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True
        )
    return float(fresh.stdout.strip()), float(warm.stdout.strip())


def _numpy_backward(Fx, Fu, d, mu):
    """The same Riccati sweep as the compiled kernel, as a plain per-knot numpy loop."""
    T = Fx.shape[0]
    Vx, Vxx = d.vx.copy(), d.vxx.copy()
    nu = Fu.shape[2]
    eye = np.eye(nu)
    for t in range(T - 1, -1, -1):
        A, B = Fx[t], Fu[t]
        Qx = d.lx[t] + A.T @ Vx
        Qu = d.lu[t] + B.T @ Vx
        VA, VB = Vxx @ A, Vxx @ B
        Qxx = d.lxx[t] + A.T @ VA
        Quu = d.luu[t] + B.T @ VB
        Qux = d.lux[t] + B.T @ VA
        L = np.linalg.cholesky(Quu + mu * eye)
        k = -np.linalg.solve(L.T, np.linalg.solve(L, Qu))
        K = -np.linalg.solve(L.T, np.linalg.solve(L, Qux))
        Vx = Qx + K.T @ (Quu @ k + Qu) + Qux.T @ k
        Vxx = Qxx + K.T @ (Quu @ K + Qux) + Qux.T @ K
        Vxx = 0.5 * (Vxx + Vxx.T)
    return Vx


def _backward_compare(solver, T, repeat):
    """Time one backward pass at the solver's last nominal: compiled kernel vs numpy loop."""
    ws = solver._ws
    Fx, Fu, d = ws.Fx[0][:T], ws.Fu[0][:T], ws.derivs.head(T)
    us = ws.us[0][:T]
    t_nb, _ = _best(lambda: solver._backward(ws, T, 0.0, 0.0, Fx, Fu, d, us), repeat)
    t_np, Vx0 = _best(lambda: _numpy_backward(Fx, Fu, d, 0.0), max(1, repeat // 2))
    solver._backward(ws, T, 0.0, 0.0, Fx, Fu, d, us)
    assert np.allclose(Vx0, ws.Vx[0], rtol=1e-8, atol=1e-12)
    return t_nb, t_np


def _episode_time() -> float:
    robot = load_robot("two_link_arm")
    K = 2000
    ctrl = ILQGController(robot, paper_arm_cost(XG_ARM), K)
    t0 = time.perf_counter()
    replanning_episode(
        robot, ctrl, X0_ARM, K, replan_every=100, delta_ctrl=1e-6, noise_std=2e-4, seed=0
    )
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=7, help="interleaved repeats (>= 5)")
    ap.add_argument("--no-extras", action="store_true", help="only the three solver comparisons")
    ap.add_argument(
        "--problems", nargs="+", default=["ur5", "panda", "arm"], choices=["ur5", "panda", "arm"]
    )
    args = ap.parse_args()
    numba.set_num_threads(1)
    import crocoddyl  # noqa: F401  (loaded once, on one thread)

    out: dict[str, float | int] = {"omp_num_threads": 1, "numba_threads": numba.get_num_threads()}
    if not args.no_extras:
        compile_s, load_s = _compile_time()
        out["numba_first_run_s"], out["numba_cached_run_s"] = compile_s, load_s
        print(
            f"numba: first process with an empty cache {compile_s:.2f} s (import + compile + "
            f"tiny solve), with the cache {load_s:.2f} s"
        )

    # ------------------------------------------------------------- ur5
    if "ur5" in args.problems:
        _ur5(args, out)
    if "panda" in args.problems:
        _panda(args, out)
    if "arm" in args.problems:
        _arm_and_extras(args, out)
    print(
        json.dumps({k: (float(f"{v:.6g}") if isinstance(v, float) else v) for k, v in out.items()})
    )


def _ur5(args, out) -> None:
    import crocoddyl

    ur5 = load_robot("ur5")
    ur5.model.gravity = pin.Motion.Zero()
    xg5 = np.concatenate([np.array([1.5, -1.5, 1.5, 1.5, 1.5, 1.5]), np.zeros(6)])
    _compare(
        "ur5", "BoxFDDP", ur5, np.zeros(12), 100,
        np.concatenate([np.ones(6), np.full(6, 0.01)]), np.full(6, 1e-4),
        np.concatenate([np.full(6, 1e3), np.full(6, 1e2)]), xg5, True,
        crocoddyl.SolverBoxFDDP, args.repeat, out,
    )  # fmt: skip


def _panda(args, out) -> None:
    import crocoddyl

    panda = load_robot("panda")
    panda.model.gravity = pin.Motion.Zero()
    q0 = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])
    qg = q0 + np.array([1.0, 0.8, 1.0, 0.8, 1.5, -1.0, 1.5])
    _compare(
        "panda", "BoxFDDP", panda, np.concatenate([q0, np.zeros(7)]), 200,
        np.concatenate([np.ones(7), np.full(7, 0.01)]), np.full(7, 1e-4),
        np.concatenate([np.full(7, 1e3), np.full(7, 1e2)]),
        np.concatenate([qg, np.zeros(7)]), True, crocoddyl.SolverBoxFDDP, args.repeat, out,
    )  # fmt: skip


def _arm_and_extras(args, out) -> None:
    import crocoddyl

    arm = load_robot("two_link_arm")
    T = 2000
    cost = paper_arm_cost(XG_ARM)
    solver, res = _compare(
        "arm", "FDDP", arm, X0_ARM, T, np.zeros(4), np.full(2, 1e-4),
        np.array([1e4, 1e4, 1e3, 1e3]), XG_ARM, False, crocoddyl.SolverFDDP, args.repeat, out,
    )  # fmt: skip

    if not args.no_extras:
        t_nb, t_np = _backward_compare(solver, T, args.repeat)
        out.update(backward_numba_ms=1e3 * t_nb, backward_numpy_loop_ms=1e3 * t_np)
        print(
            f"one backward pass, arm T={T}: compiled {1e3 * t_nb:.2f} ms, per-knot numpy loop "
            f"{1e3 * t_np:.1f} ms ({t_np / t_nb:.0f}x)"
        )
        t_pc, _ = _best(lambda: policy_cost(res.policy, arm, cost, 0, X0_ARM, T), args.repeat)
        out["policy_cost_T2000_ms"] = 1e3 * t_pc
        print(f"policy_cost at T=2000: {1e3 * t_pc:.2f} ms")
        # warm vs cold replan 1 s in
        rng = np.random.default_rng(5)
        x = X0_ARM.copy()
        for k in range(100):
            x = arm.step(x, res.policy(k, x)) + rng.normal(0.0, 2e-4, 4)
        t_w, warm = _best(lambda: solver.solve(x, T - 100, 100, warm_start=res.policy), args.repeat)
        t_c, cold = _best(lambda: solver.solve(x, T - 100, 100), args.repeat)
        out.update(
            replan_warm_iterations=warm.iterations,
            replan_cold_iterations=cold.iterations,
            replan_warm_ms=1e3 * t_w,
            replan_cold_ms=1e3 * t_c,
        )
        print(
            f"replan at k=100: warm {warm.iterations} it {1e3 * t_w:.1f} ms, cold "
            f"{cold.iterations} it {1e3 * t_c:.1f} ms, costs {warm.cost:.10e} / {cold.cost:.10e}"
        )
        t_ep, _ = _best(_episode_time, max(1, args.repeat // 2))
        out["episode_s"] = t_ep
        print(f"closed-loop paper episode (2000 steps, 20 warm replans, 2 J_pi each): {t_ep:.2f} s")


if __name__ == "__main__":
    main()
