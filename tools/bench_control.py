"""Benchmark of evtele's iLQG against Crocoddyl (not a test; ``make bench``).

Problems (the same as tests/test_control_crocoddyl.py, built by
``evtele.control.benchmarks.crocoddyl_problem``):

- arm: the paper's reach, two-link arm, T = 2000, ts = 0.01, no limits,
  against ``crocoddyl.SolverFDDP``;
- ur5: UR5 reach with its URDF torque limits (150/28 Nm), T = 100, against
  ``crocoddyl.SolverBoxFDDP``. Gravity is set to zero on both sides, because
  Crocoddyl 3.2.1's FreeFwdDynamics ignores it under pin 4.1.0.

Both solvers start from the same zero-torque rollout and run to the same
accuracy (see TH_STOP / SETTINGS); solver objects are built outside the timing.
Each timing is the best of ``--repeat`` runs (the machine is shared). Also
reported: numba compile time (fresh cache, in a subprocess) and cached load
time, ``policy_cost`` at T = 2000, a warm vs a cold replan, and the closed-loop
paper episode. The last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np
import pinocchio as pin

from evtele.control import (
    ILQGController,
    ILQGSettings,
    ILQGSolver,
    QuadraticCost,
    paper_arm_cost,
    policy_cost,
)
from evtele.control.benchmarks import crocoddyl_problem, replanning_episode
from evtele.robot import load_robot

# Both solvers run to the same accuracy (cost to ~1e-12 relative): Crocoddyl's
# default th_stop (1e-9) stops the arm after 4 iterations, 5e-6 away in cost.
TH_STOP = 1e-16
SETTINGS = ILQGSettings(tol_cost_rel=1e-12, tol_grad=1e-10, max_iterations=100)

X0_ARM = np.array([0.0, np.pi, 0.0, 0.0])
XG_ARM = np.array([np.pi / 2, 0.0, 0.0, 0.0])


def _best(fn, repeat):
    best, out = np.inf, None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def _crocoddyl_from_rest(solver_cls, problem, T, nu, max_iter):
    """A closure that runs ``solver_cls`` on ``problem`` from the zero-torque rollout.

    The solver and the initial guess are built here, outside the timing; each
    call solves again from the same guess and returns the solver.
    """
    us0 = [np.zeros(nu)] * T
    xs0 = problem.rollout(us0)
    solver = solver_cls(problem)
    solver.th_stop = TH_STOP

    def run():
        solver.solve(xs0, us0, max_iter, True)
        return solver

    return run


def _versus(
    name: str, t_ev: float, it_ev: int, cost_ev: float, t_cr: float, it_cr: int, cost_cr: float
) -> dict[str, float | int]:
    """JSON fields ``{name}_*`` of one evtele-vs-Crocoddyl solve: iterations, times, ratios."""
    return {
        f"{name}_evtele_iterations": it_ev,
        f"{name}_crocoddyl_iterations": it_cr,
        f"{name}_evtele_total_s": t_ev,
        f"{name}_crocoddyl_total_s": t_cr,
        f"{name}_evtele_per_iter_ms": 1e3 * t_ev / it_ev,
        f"{name}_crocoddyl_per_iter_ms": 1e3 * t_cr / it_cr,
        f"{name}_per_iter_ratio": (t_ev / it_ev) / (t_cr / it_cr),
        f"{name}_total_ratio": t_ev / t_cr,
        f"{name}_cost_rel_diff": abs(cost_ev - cost_cr) / abs(cost_cr),
    }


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
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    import crocoddyl

    out: dict[str, float | int] = {}
    compile_s, load_s = _compile_time()
    out["numba_first_run_s"], out["numba_cached_run_s"] = compile_s, load_s
    print(
        f"numba: first process with an empty cache {compile_s:.2f} s (import + compile + "
        f"tiny solve), with the cache {load_s:.2f} s"
    )

    # ------------------------------------------------------------- arm
    arm = load_robot("two_link_arm")
    T = 2000
    cost = paper_arm_cost(XG_ARM)
    solver = ILQGSolver(arm, cost, SETTINGS)
    solver.solve(X0_ARM, T)
    t_ev, res = _best(lambda: solver.solve(X0_ARM, T), args.repeat)
    prob = crocoddyl_problem(
        arm, X0_ARM, T, np.zeros(4), np.full(2, 1e-4), np.array([1e4, 1e4, 1e3, 1e3]), XG_ARM, False
    )
    croc_arm = _crocoddyl_from_rest(crocoddyl.SolverFDDP, prob, T, 2, 100)
    t_cr, s_arm = _best(croc_arm, args.repeat)
    it_ev, it_cr = res.iterations, s_arm.iter
    # Crocoddyl runs its knots on nthreads OpenMP threads by default; evtele is
    # single-threaded. Also time Crocoddyl on one thread (on a loaded 2-core
    # machine its threaded timing is the noisier one).
    nthreads = prob.nthreads
    prob.nthreads = 1
    t_cr1, s_arm1 = _best(croc_arm, args.repeat)
    prob.nthreads = nthreads
    out["arm_crocoddyl_nthreads"] = int(nthreads)
    out["arm_per_iter_ratio_vs_1thread"] = (t_ev / it_ev) / (t_cr1 / s_arm1.iter)
    out.update(_versus("arm", t_ev, it_ev, res.cost, t_cr, it_cr, s_arm.cost))
    tm = res.timings
    print(
        f"arm T={T}: evtele {it_ev} it, {1e3 * t_ev:.1f} ms ({1e3 * t_ev / it_ev:.2f} ms/it; "
        f"forward+jacobians {1e3 * tm.forward_s:.1f}, backward {1e3 * tm.backward_s:.1f}, "
        f"cost derivatives {1e3 * tm.derivatives_s:.1f} ms) | crocoddyl FDDP {it_cr} it, "
        f"{1e3 * t_cr:.1f} ms ({1e3 * t_cr / it_cr:.2f} ms/it, {nthreads} threads; "
        f"{1e3 * t_cr1 / s_arm1.iter:.2f} ms/it on 1 thread) | ratio per it "
        f"{out['arm_per_iter_ratio']:.2f}, total {out['arm_total_ratio']:.2f} | cost "
        f"{res.cost:.12e} vs {s_arm.cost:.12e}"
    )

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
        f"replan at k=100: warm {warm.iterations} it {1e3 * t_w:.1f} ms, cold {cold.iterations} "
        f"it {1e3 * t_c:.1f} ms, costs {warm.cost:.10e} / {cold.cost:.10e}"
    )

    t_ep, _ = _best(_episode_time, max(1, args.repeat // 2))
    out["episode_s"] = t_ep
    print(f"closed-loop paper episode (2000 steps, 20 warm replans, 2 J_pi each): {t_ep:.2f} s")

    # ------------------------------------------------------------- ur5
    ur5 = load_robot("ur5")
    ur5.model.gravity = pin.Motion.Zero()
    T5 = 100
    x0 = np.zeros(12)
    xg = np.concatenate([np.array([1.5, -1.5, 1.5, 1.5, 1.5, 1.5]), np.zeros(6)])
    Q = np.concatenate([np.ones(6), np.full(6, 0.01)])
    R = np.full(6, 1e-4)
    Qf = np.concatenate([np.full(6, 1e3), np.full(6, 1e2)])
    c5 = QuadraticCost(Q=Q, R=R, Qf=Qf, x_ref=xg)
    s5 = ILQGSolver(ur5, c5, SETTINGS)
    s5.solve(x0, T5)
    t_ev5, r5 = _best(lambda: s5.solve(x0, T5), args.repeat)
    prob5 = crocoddyl_problem(ur5, x0, T5, Q, R, Qf, xg, True)
    croc_ur5 = _crocoddyl_from_rest(crocoddyl.SolverBoxFDDP, prob5, T5, 6, 200)
    t_cr5, sc5 = _best(croc_ur5, args.repeat)
    out.update(_versus("ur5", t_ev5, r5.iterations, r5.cost, t_cr5, sc5.iter, sc5.cost))
    out["ur5_qp_solves"] = r5.qp_solves
    print(
        f"ur5 T={T5} (limits): evtele {r5.iterations} it, {1e3 * t_ev5:.1f} ms "
        f"({1e3 * t_ev5 / r5.iterations:.2f} ms/it, {r5.qp_solves} box QPs in "
        f"{1e3 * r5.timings.qp_s:.1f} ms) | crocoddyl BoxFDDP {sc5.iter} it, {1e3 * t_cr5:.1f} ms "
        f"({1e3 * t_cr5 / sc5.iter:.2f} ms/it) | ratio per it {out['ur5_per_iter_ratio']:.2f}, "
        f"total {out['ur5_total_ratio']:.2f} | cost {r5.cost:.12e} vs {sc5.cost:.12e}"
    )
    print(json.dumps({k: (round(v, 6) if isinstance(v, float) else v) for k, v in out.items()}))


if __name__ == "__main__":
    main()
