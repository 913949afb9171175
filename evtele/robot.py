"""Robot model: the paper's dynamics (1) and measurements (2), from Pinocchio.

State ``x = (q, v)`` with ``nx = nq + nv``; input ``u = tau`` (joint torques,
``nu = nv``). The discrete dynamics ``x_{k+1} = f(x_k, u_k)`` integrate the
continuous forward dynamics ``a = ABA(q, v, tau)`` over one sampling period
``ts_s`` with either

- ``"euler"`` (default): semi-implicit Euler, the scheme of Crocoddyl's
  ``IntegratedActionModelEuler``::

      v+ = v + a ts,   q+ = q + v+ ts

- ``"rk4"``: the classical fourth-order Runge-Kutta scheme on ``(q, v)``.

The Jacobians ``df/dx`` and ``df/du`` are built from Pinocchio's analytic ABA
derivatives (``computeABADerivatives``), chained through the integrator; they
are never finite differences.

Scope: configuration spaces that are vector spaces (``nq == nv``: revolute and
prismatic joints, fixed base). A free-flyer, planar or continuous
(unbounded revolute) joint raises :class:`UnsupportedRobotError` at load time,
naming the joint.

Torque limits: from the URDF ``effort`` attribute, overridable. An effort of 0
or a missing attribute means "no limit" (URDF uses 0 for "unspecified"), and
becomes ``inf`` here. The model is frictionless and undamped: the paper states
no friction, and Pinocchio's ABA ignores the URDF damping fields.

Pinocchio ``Data`` is kept per thread, so one :class:`RobotModel` may be used
by the robot node and the operator node running in different threads.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import tempfile
import threading
import xml.etree.ElementTree as ET
from abc import ABC, abstractmethod
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import pinocchio as pin

from evtele._linalg import euler_step, euler_step_jacobians, euler_step_with_jacobians
from evtele.errors import DimensionError, RobotLoadError, UnsupportedRobotError

__all__ = [
    "JointFriction",
    "RobotModel",
    "load_robot",
    "available_robots",
    "in_scope_robots",
    "robot_scope",
    "quick_scope",
    "Measurement",
    "JointPositionMeasurement",
    "EndEffectorPositionMeasurement",
    "SHIPPED_ROBOTS_DIR",
]

Integrator = Literal["euler", "rk4"]

_log = logging.getLogger(__name__)


def _shipped_robots_dir() -> Path:
    """``evtele/robots`` inside an installed wheel, else ``robots/`` at the top of the
    checkout (an editable install or a plain checkout). pyproject.toml maps the
    checkout's ``robots/`` into the wheel as ``evtele/robots``."""
    pkg = Path(__file__).resolve().parent
    installed = pkg / "robots"
    return installed if installed.is_dir() else pkg.parent / "robots"


#: Folder of the robot descriptions and task files that ship with evtele.
SHIPPED_ROBOTS_DIR = _shipped_robots_dir()

# example-robot-data robots that need a reduction to fit the scope, with the
# joints to lock at their neutral position.
_LOCKED_JOINTS: dict[str, tuple[str, ...]] = {
    "panda": ("panda_finger_joint1", "panda_finger_joint2"),
}
# End-effector frame per example-robot-data robot (default: the last frame).
_EE_FRAMES: dict[str, str] = {
    "ur5": "tool0",
    "ur3": "tool0",
    "ur10": "tool0",
    "panda": "panda_hand",
    "double_pendulum": "link2",
    "double_pendulum_simple": "link2",
}


@dataclass(frozen=True, eq=False)
class JointFriction:
    """Joint friction as a torque added to the applied one, ``[nv]`` per joint.

    ``tau_f(v) = -viscous * v - coulomb * tanh(v / smoothing_velocity)``: viscous
    (N m s/rad) plus Coulomb (N m), the Coulomb term smoothed near ``v = 0`` so that
    the dynamics stay differentiable (its slope at rest is ``coulomb /
    smoothing_velocity``). Pinocchio's ABA ignores a URDF's ``damping`` and
    ``friction``, so this is where friction enters evtele's dynamics.
    """

    viscous: np.ndarray
    coulomb: np.ndarray
    smoothing_velocity: float = 0.01

    def __post_init__(self) -> None:
        b = np.array(self.viscous, dtype=float)
        c = np.array(self.coulomb, dtype=float)
        if b.shape != c.shape or b.ndim != 1:
            raise DimensionError(
                f"friction: viscous {b.shape} and coulomb {c.shape} must be vectors of one size"
            )
        if not all(np.all(np.isfinite(a) & (a >= 0)) for a in (b, c)):
            raise RobotLoadError("friction: viscous and coulomb must be finite and >= 0")
        vs = float(self.smoothing_velocity)
        if not (vs > 0 and math.isfinite(vs)):
            raise RobotLoadError(f"friction: smoothing_velocity={vs!r} must be > 0 (rad/s)")
        b.setflags(write=False)
        c.setflags(write=False)
        object.__setattr__(self, "viscous", b)
        object.__setattr__(self, "coulomb", c)
        object.__setattr__(self, "smoothing_velocity", vs)

    def torque(self, v: np.ndarray) -> np.ndarray:
        """``tau_f(v) [nv]``."""
        return -self.viscous * v - self.coulomb * np.tanh(v / self.smoothing_velocity)

    def torque_and_slope(self, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(tau_f(v), d tau_f / dv)``, both ``[nv]`` (the Jacobian is diagonal)."""
        th = np.tanh(v / self.smoothing_velocity)
        tau = -self.viscous * v - self.coulomb * th
        slope = -self.viscous - (self.coulomb / self.smoothing_velocity) * (1.0 - th * th)
        return tau, slope


@dataclass(eq=False)
class RobotModel:
    """A fixed-base robot with vector-space configuration, discretised in time.

    Build it with :func:`load_robot`. Arrays are ``float64``; ``x`` has shape
    ``[nx]`` and ``u`` shape ``[nu]``.
    """

    name: str
    model: pin.Model
    visual_model: pin.GeometryModel | None = None
    collision_model: pin.GeometryModel | None = None
    ts_s: float = 0.01
    integrator: Integrator = "euler"
    ee_frame: str = ""
    u_max: np.ndarray = field(default_factory=lambda: np.zeros(0))
    source: str = ""
    friction: JointFriction | None = None  # None: no friction (Pinocchio's ABA alone)
    _local: threading.local = field(default_factory=threading.local, repr=False)

    def __post_init__(self) -> None:
        if self.integrator not in ("euler", "rk4"):
            raise RobotLoadError(f"integrator {self.integrator!r} is unknown; use 'euler' or 'rk4'")
        if not (self.ts_s > 0 and np.isfinite(self.ts_s)):
            raise RobotLoadError(f"ts_s={self.ts_s!r} must be a positive number of seconds")
        # sizes are read on every step of every loop: keep them as plain ints
        self._nq, self._nv = int(self.model.nq), int(self.model.nv)
        if not self.ee_frame:
            self.ee_frame = self.model.frames[self.model.nframes - 1].name
        if not self.model.existFrame(self.ee_frame):
            names = [f.name for f in self.model.frames]
            raise RobotLoadError(
                f"end-effector frame {self.ee_frame!r} is not in robot {self.name!r}; "
                f"choose one of {names}"
            )
        self.ee_frame_id = self.model.getFrameId(self.ee_frame)
        u_max = np.asarray(self.u_max, dtype=float)
        if u_max.size == 0:
            u_max = _effort_to_limits(self.model.effortLimit)
        elif u_max.shape != (self.nu,):
            raise DimensionError(
                f"u_max has shape {u_max.shape} but robot {self.name!r} has nu={self.nu}; "
                f"give one limit per joint (inf for none)"
            )
        if np.any(u_max <= 0):
            raise RobotLoadError(f"u_max={u_max.tolist()} must be positive (use inf for no limit)")
        u_max.setflags(write=False)
        self.u_max = u_max
        if self.friction is not None and self.friction.viscous.shape != (self._nv,):
            raise DimensionError(
                f"friction has {self.friction.viscous.shape[0]} joints but robot "
                f"{self.name!r} has nv={self._nv}; give one value per joint"
            )

    # ------------------------------------------------------------------ sizes
    @property
    def nq(self) -> int:
        return self._nq

    @property
    def nv(self) -> int:
        return self._nv

    @property
    def nx(self) -> int:
        return self._nq + self._nv

    @property
    def nu(self) -> int:
        return self.nv

    @property
    def u_min(self) -> np.ndarray:
        return -self.u_max

    @property
    def has_torque_limits(self) -> bool:
        return bool(np.any(np.isfinite(self.u_max)))

    @property
    def data(self) -> pin.Data:
        """Pinocchio data for the calling thread."""
        d = getattr(self._local, "data", None)
        if d is None:
            d = self.model.createData()
            self._local.data = d
        return d

    def with_options(
        self,
        *,
        ts_s: float | None = None,
        integrator: Integrator | None = None,
        u_max: np.ndarray | None = None,
        friction: JointFriction | None | bool = False,
    ) -> RobotModel:
        """A copy with other sampling time, integrator, torque limits or friction
        (``friction=None``: none; the default ``False`` keeps this model's)."""
        return RobotModel(
            name=self.name,
            model=self.model,
            visual_model=self.visual_model,
            collision_model=self.collision_model,
            ts_s=self.ts_s if ts_s is None else float(ts_s),
            integrator=self.integrator if integrator is None else integrator,
            ee_frame=self.ee_frame,
            u_max=self.u_max if u_max is None else np.asarray(u_max, dtype=float),
            source=self.source,
            friction=self.friction if friction is False else friction,  # type: ignore[arg-type]
        )

    def position_limits(self) -> tuple[np.ndarray, np.ndarray]:
        """``[nq]`` lower and upper joint position limits from the URDF; ``-inf``/``inf``
        where a joint has none (equal limits, URDF's "unspecified" 0 0, or not finite)."""
        lo = np.asarray(self.model.lowerPositionLimit, dtype=float).copy()
        hi = np.asarray(self.model.upperPositionLimit, dtype=float).copy()
        with np.errstate(over="ignore", invalid="ignore"):
            span = hi - lo
        unlimited = ~((span > 0) & np.isfinite(span))
        lo[unlimited], hi[unlimited] = -np.inf, np.inf
        return lo, hi

    def joint_names_q(self) -> list[str]:
        """Name of the joint of each configuration coordinate, ``[nq]``."""
        names = [""] * self.nq
        for jid in range(1, self.model.njoints):
            j = self.model.joints[jid]
            for i in range(j.idx_q, j.idx_q + j.nq):
                names[i] = str(self.model.names[jid])
        return names

    def neutral_state(self) -> np.ndarray:
        """``[nx]``: neutral configuration, zero velocity."""
        return np.concatenate([pin.neutral(self.model), np.zeros(self.nv)])

    def check_state(self, x: np.ndarray, name: str = "x") -> np.ndarray:
        x = np.asarray(x, dtype=float)
        if x.shape != (self.nx,):
            raise DimensionError(
                f"{name} has shape {x.shape}, robot {self.name!r} needs ({self.nx},) = (q, v)"
            )
        return x

    # -------------------------------------------------------------- dynamics
    def acceleration(self, q: np.ndarray, v: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """Forward dynamics ``a = M(q)^-1 (tau + tau_f(v) - b(q, v))`` by ABA, ``[nv]``."""
        return pin.aba(self.model, self.data, q, v, self._with_friction(v, tau)).copy()

    def _with_friction(self, v: np.ndarray, u: np.ndarray) -> np.ndarray:
        return u if self.friction is None else u + self.friction.torque(v)

    def _xdot_derivs(
        self, x: np.ndarray, u: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Continuous ``xdot = (v, a)`` and its Jacobians ``[nx, nx]``, ``[nx, nu]``."""
        nq = self.nq
        q, v = x[:nq], x[nq:]
        if self.friction is None:
            da_dq, da_dv, da_du = pin.computeABADerivatives(self.model, self.data, q, v, u)
        else:
            tau_f, slope = self.friction.torque_and_slope(v)
            da_dq, da_dv, da_du = pin.computeABADerivatives(self.model, self.data, q, v, u + tau_f)
            da_dv = da_dv + da_du * slope  # d a / d v through tau_f: Minv diag(slope)
        a = self.data.ddq.copy()
        nx, nv = self.nx, self.nv
        A = np.zeros((nx, nx))
        A[:nq, nq:] = np.eye(nv)
        A[nq:, :nq] = da_dq
        A[nq:, nq:] = da_dv
        B = np.zeros((nx, nv))
        B[nq:, :] = da_du
        return np.concatenate([v, a]), A, B

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Discrete dynamics ``f(x, u)`` of eq. (1) without noise, ``[nx]``."""
        nq, dt = self.nq, self.ts_s
        if self.integrator == "euler":
            q, v = x[:nq], x[nq:]
            a = pin.aba(self.model, self.data, q, v, self._with_friction(v, u))
            if nq == self.nv and x.dtype == np.float64:
                x_next = np.empty(2 * nq)
                euler_step(dt, q, v, a, x_next)  # compiled, the same arithmetic
                return x_next
            v_next = v + a * dt
            return np.concatenate([q + v_next * dt, v_next])
        k1 = self._xdot(x, u)
        k2 = self._xdot(x + 0.5 * dt * k1, u)
        k3 = self._xdot(x + 0.5 * dt * k2, u)
        k4 = self._xdot(x + dt * k3, u)
        return x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)

    def _xdot(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        nq = self.nq
        v = x[nq:]
        a = pin.aba(self.model, self.data, x[:nq], v, self._with_friction(v, u))
        return np.concatenate([v, a])

    def step_derivatives(
        self, x: np.ndarray, u: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``f(x, u)`` and its analytic Jacobians ``Fx [nx, nx]``, ``Fu [nx, nu]``."""
        nq, nv, dt = self.nq, self.nv, self.ts_s
        if self.integrator == "euler":
            q, v = x[:nq], x[nq:]
            data = self.data
            if self.friction is None:
                da_dq, da_dv, minv = pin.computeABADerivatives(self.model, data, q, v, u)
            else:
                tau_f, slope = self.friction.torque_and_slope(v)
                da_dq, da_dv, minv = pin.computeABADerivatives(self.model, data, q, v, u + tau_f)
                da_dv = np.ascontiguousarray(da_dv + minv * slope)  # Minv diag(slope)
            nx = nq + nv
            x_next = np.empty(nx)
            Fx = np.empty((nx, nx))
            Fu = np.empty((nx, nv))
            if nq == nv and x.dtype == np.float64:
                # one compiled call for the step and its Jacobians (the same arithmetic)
                euler_step_with_jacobians(dt, q, v, data.ddq, da_dq, da_dv, minv, x_next, Fx, Fu)
                return x_next, Fx, Fu
            np.multiply(data.ddq, dt, out=x_next[nq:])
            x_next[nq:] += v
            np.multiply(x_next[nq:], dt, out=x_next[:nq])
            x_next[:nq] += q
            euler_step_jacobians(dt, da_dq, da_dv, minv, Fx, Fu)
            return x_next, Fx, Fu
        eye = np.eye(self.nx)
        k1, A1, B1 = self._xdot_derivs(x, u)
        x2 = x + 0.5 * dt * k1
        k2, A2, B2 = self._xdot_derivs(x2, u)
        x3 = x + 0.5 * dt * k2
        k3, A3, B3 = self._xdot_derivs(x3, u)
        x4 = x + dt * k3
        k4, A4, B4 = self._xdot_derivs(x4, u)
        dk1x, dk1u = A1, B1
        dk2x = A2 @ (eye + 0.5 * dt * dk1x)
        dk2u = A2 @ (0.5 * dt * dk1u) + B2
        dk3x = A3 @ (eye + 0.5 * dt * dk2x)
        dk3u = A3 @ (0.5 * dt * dk2u) + B3
        dk4x = A4 @ (eye + dt * dk3x)
        dk4u = A4 @ (dt * dk3u) + B4
        x_next = x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        Fx = eye + (dt / 6.0) * (dk1x + 2.0 * dk2x + 2.0 * dk3x + dk4x)
        Fu = (dt / 6.0) * (dk1u + 2.0 * dk2u + 2.0 * dk3u + dk4u)
        return x_next, Fx, Fu

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """Joint-space inertia ``M(q)`` (CRBA, symmetrised), ``[nv, nv]``."""
        M = pin.crba(self.model, self.data, q)
        return np.triu(M) + np.triu(M, 1).T

    def gravity_torque(self, q: np.ndarray) -> np.ndarray:
        """Generalised gravity ``g(q)``, ``[nv]``."""
        return pin.computeGeneralizedGravity(self.model, self.data, q).copy()

    # ------------------------------------------------------------ kinematics
    def ee_position(self, q: np.ndarray) -> np.ndarray:
        """World position of the end-effector frame, ``[3]``."""
        pin.framesForwardKinematics(self.model, self.data, q)
        return self.data.oMf[self.ee_frame_id].translation.copy()

    def ee_jacobian(self, q: np.ndarray) -> np.ndarray:
        """``d p_ee / d q`` in the world frame, ``[3, nv]``."""
        J = pin.computeFrameJacobian(
            self.model, self.data, q, self.ee_frame_id, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        )
        return J[:3, :].copy()

    def clip_torque(self, u: np.ndarray) -> np.ndarray:
        return np.clip(u, -self.u_max, self.u_max)


def _effort_to_limits(effort: np.ndarray) -> np.ndarray:
    e = np.asarray(effort, dtype=float).copy()
    e[~(e > 0)] = np.inf  # 0 or NaN: "unspecified" in URDF, i.e. no limit
    return e


_SCOPE_HINT = (
    "evtele supports fixed-base robots with revolute or prismatic joints only "
    "(no free-flyer, planar or continuous joints)"
)


def _check_scope(model: pin.Model, name: str) -> None:
    for jid in range(1, model.njoints):
        j = model.joints[jid]
        if j.nq != j.nv:
            raise UnsupportedRobotError(
                f"robot {name!r}: joint {model.names[jid]!r} ({j.shortname()}) has nq={j.nq} "
                f"!= nv={j.nv}; {_SCOPE_HINT}"
            )


# ------------------------------------------------------------------- loading
def available_robots() -> dict[str, str]:
    """Names that :func:`load_robot` accepts, mapped to where they come from."""
    out: dict[str, str] = {}
    if SHIPPED_ROBOTS_DIR.is_dir():
        for d in sorted(SHIPPED_ROBOTS_DIR.iterdir()):
            if (d / f"{d.name}.urdf").is_file():
                out[d.name] = "shipped URDF"
    try:
        import example_robot_data as erd

        for n in erd.ROBOTS:
            out.setdefault(n, "example-robot-data")
    except ImportError:  # pragma: no cover - dependency is required
        pass
    return out


def robot_scope(names: list[str] | None = None) -> dict[str, str | None]:
    """Whether each robot is in scope: ``None`` if :func:`load_robot` accepts it, else why not.

    ``names`` defaults to every example-robot-data name (``example_robot_data.ROBOTS``).
    The reason is the one-line message of the :class:`UnsupportedRobotError` or
    :class:`RobotLoadError` that loading raises, without the robot's name and
    the general scope statement. Every robot is loaded in full (meshes
    included), which for all of example-robot-data takes about a minute.
    """
    if names is None:
        import example_robot_data as erd

        names = list(erd.ROBOTS)
    out: dict[str, str | None] = {}
    for name in names:
        try:
            load_robot(name)
        except (UnsupportedRobotError, RobotLoadError) as err:
            msg = str(err).removeprefix(f"robot {name!r}: ").removesuffix(f"; {_SCOPE_HINT}")
            out[name] = msg
        else:
            out[name] = None
    return out


_OUT_OF_SCOPE_JOINTS = ("floating", "planar", "continuous")


def quick_scope(names: list[str] | None = None) -> dict[str, str | None]:
    """Like :func:`robot_scope`, from each robot's description alone, without building it.

    A robot is out of scope if example-robot-data adds a free-flyer base, if it
    is described by SDF rather than URDF (not read here), or if its URDF has a
    floating, planar or continuous joint. Reading the XML of all of
    example-robot-data takes well under a second; ``tests/test_cli.py`` checks
    the result against ``tests/robots_in_scope.txt`` (made by full loading).
    """
    import example_robot_data as erd

    names = list(erd.ROBOTS) if names is None else names
    out: dict[str, str | None] = {}
    for name in names:
        loader = erd.ROBOTS.get(name)
        if loader is None:
            out[name] = "not an example-robot-data name"
        elif loader.free_flyer:
            out[name] = "free-flyer base"
        elif not loader.urdf_filename:
            out[name] = "SDF description (not checked)"
        else:
            out[name] = _urdf_joint_scope(loader)
    return out


def _urdf_joint_scope(loader: type) -> str | None:
    from os.path import join

    from example_robot_data.robots_loader import getModelPath

    rel = join(loader.path, loader.urdf_subpath, loader.urdf_filename)  # type: ignore[attr-defined]
    try:
        root = ET.parse(join(loader.model_path or getModelPath(rel), rel)).getroot()  # type: ignore[attr-defined]
    except (OSError, ET.ParseError) as err:
        return f"description not readable ({type(err).__name__})"
    except Exception as err:  # getModelPath raises IOError subclasses or others
        return f"description not found ({type(err).__name__})"
    for j in root.iter("joint"):
        if j.get("type") in _OUT_OF_SCOPE_JOINTS:
            return f"joint {j.get('name')!r} is {j.get('type')}"
    return None


def in_scope_robots() -> list[str]:
    """example-robot-data names that load with a fixed base and ``nq == nv``, in its order.

    Loads every candidate (about a minute, see :func:`robot_scope`);
    ``tools/list_robots.py`` keeps the result in ``tests/robots_in_scope.txt``.
    """
    return [name for name, why in robot_scope().items() if why is None]


def load_robot(
    name_or_path: str | Path,
    *,
    ts_s: float = 0.01,
    integrator: Integrator = "euler",
    u_max: np.ndarray | list[float] | None = None,
    ee_frame: str | None = None,
    locked_joints: tuple[str, ...] | None = None,
) -> RobotModel:
    """Load a robot from a URDF path, a shipped robot, or an example-robot-data name.

    ``name_or_path`` is tried in this order: an existing ``.urdf`` file; a robot
    shipped under ``robots/<name>/<name>.urdf``; an example-robot-data name.
    Panda's two finger joints are locked, giving the 7-joint arm.
    """
    spec = str(name_or_path)
    p = Path(spec)
    if spec.endswith(".urdf") or p.suffix == ".urdf" or p.is_file():
        model, vis, col = _load_urdf(p)
        name = p.stem
        source = str(p)
    elif (SHIPPED_ROBOTS_DIR / spec / f"{spec}.urdf").is_file():
        model, vis, col = _load_urdf(SHIPPED_ROBOTS_DIR / spec / f"{spec}.urdf")
        name, source = spec, f"shipped:{spec}"
    else:
        model, vis, col = _load_erd(spec)
        name, source = spec, f"example-robot-data:{spec}"
    locks = _LOCKED_JOINTS.get(name, ()) if locked_joints is None else locked_joints
    if locks:
        model, vis, col = _lock_joints(model, vis, col, locks, name)
    _check_scope(model, name)
    frame = ee_frame or _EE_FRAMES.get(name, "")
    if not frame and model.existFrame("ee"):
        frame = "ee"
    return RobotModel(
        name=name,
        model=model,
        visual_model=vis,
        collision_model=col,
        ee_frame=frame,
        u_max=np.zeros(0) if u_max is None else np.asarray(u_max, dtype=float),
        source=source,
        ts_s=ts_s,
        integrator=integrator,
    )


def _load_urdf(path: Path) -> tuple[pin.Model, pin.GeometryModel, pin.GeometryModel]:
    if not path.is_file():
        raise RobotLoadError(f"URDF file {str(path)!r} does not exist; check the path")
    text = path.read_text(errors="replace")
    if "<robot" not in text:
        raise RobotLoadError(f"URDF file {str(path)!r} has no <robot> element; is it a URDF?")
    try:
        ET.fromstring(path.read_bytes())
    except ET.ParseError as err:
        raise RobotLoadError(
            f"URDF file {str(path)!r} is not well-formed XML ({err}); fix the XML"
        ) from err
    _check_urdf_numbers(ET.fromstring(path.read_bytes()), path)
    with _native_stderr_captured() as native:
        try:
            model = pin.buildModelFromUrdf(str(path))
        except Exception as err:  # pinocchio raises ValueError/RuntimeError with C++ text
            failure: Exception | None = err
        else:
            failure = None
    # urdfdom states the actual reason (which joint, which link) only on fd 2; the
    # exception just says "does not contain a valid URDF model". An "Error:" line
    # with a model built means urdfdom skipped an element (a mass it could not
    # read becomes 0): refuse that too rather than run a different robot.
    lines = native.text.splitlines()
    reasons = [ln.split(":", 1)[1].strip() for ln in lines if ln.startswith("Error:")]
    if failure is not None or reasons:
        first = str(failure).strip().splitlines()[0] if str(failure).strip() else ""
        reason = reasons[0] if reasons else first or type(failure).__name__
        raise RobotLoadError(
            f"URDF file {str(path)!r} could not be parsed completely ({reason}); fix the "
            f"joint/link definitions"
        ) from failure
    if native.text.strip():
        _log.warning("URDF parser on %s: %s", path, " ".join(native.text.split()))
    pkg_dirs = [str(path.parent), str(path.parent.parent)]
    with _native_stderr_captured():  # the geometry pass parses the file again
        try:
            vis = pin.buildGeomFromUrdf(
                model, str(path), pin.GeometryType.VISUAL, package_dirs=pkg_dirs
            )
            col = pin.buildGeomFromUrdf(
                model, str(path), pin.GeometryType.COLLISION, package_dirs=pkg_dirs
            )
        except Exception:  # meshes not found: dynamics still work, only rendering needs them
            vis = col = None
    return model, vis, col


# URDF attributes that must be finite numbers (space-separated lists allowed),
# with the elements they sit on. urdfdom reads "nan" and "inf" as valid floats
# for some of them, or drops the element with only a message on fd 2.
_URDF_NUMBERS: dict[str, tuple[str, ...]] = {
    "mass": ("value",),
    "inertia": ("ixx", "ixy", "ixz", "iyy", "iyz", "izz"),
    "origin": ("xyz", "rpy"),
    "axis": ("xyz",),
    "limit": ("lower", "upper", "effort", "velocity"),
    "dynamics": ("damping", "friction"),
}


def _check_urdf_numbers(root: ET.Element, path: Path) -> None:
    """Refuse a URDF number that is not finite (``nan``, ``inf``), or a negative mass."""
    for el in root.iter():
        for attr in _URDF_NUMBERS.get(el.tag, ()):
            text = el.get(attr)
            if text is None:
                continue
            try:
                values = [float(v) for v in text.split()]
            except ValueError:
                continue  # urdfdom names the bad token itself; see _load_urdf
            bad = [v for v in values if not np.isfinite(v)]
            if el.tag == "mass":
                bad += [v for v in values if v < 0]
            if bad:
                where = _urdf_owner(root, el)
                raise RobotLoadError(
                    f"URDF file {str(path)!r}: {where}<{el.tag} {attr}={text!r}> must be a "
                    f"finite number{' >= 0' if el.tag == 'mass' else ''}; fix the value"
                )


def _urdf_owner(root: ET.Element, target: ET.Element) -> str:
    """``"link 'name' "`` or ``"joint 'name' "`` that holds ``target``, else ``""``."""
    for tag in ("link", "joint"):
        for owner in root.iter(tag):
            if any(e is target for e in owner.iter()):
                return f"{tag} {owner.get('name')!r} "
    return ""


class _CapturedText:
    text: str = ""


@contextlib.contextmanager
def _native_stderr_captured() -> Iterator[_CapturedText]:
    """Redirect the process-level stderr (fd 2) to a temporary file.

    urdfdom reports through console_bridge straight to fd 2, bypassing
    ``sys.stderr``; catching it keeps raw C++ text off the user's terminal and
    lets the reason go into the error message. The text is available on the
    yielded object once the block has exited.
    """
    captured = _CapturedText()
    with tempfile.TemporaryFile() as tmp:
        saved = os.dup(2)
        os.dup2(tmp.fileno(), 2)
        try:
            yield captured
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            tmp.seek(0)
            captured.text = tmp.read().decode(errors="replace")


def _load_erd(name: str) -> tuple[pin.Model, pin.GeometryModel, pin.GeometryModel]:
    import example_robot_data as erd

    if name not in erd.ROBOTS:
        shipped = (
            [d.name for d in SHIPPED_ROBOTS_DIR.iterdir()] if SHIPPED_ROBOTS_DIR.is_dir() else []
        )
        raise RobotLoadError(
            f"robot {name!r} is neither a URDF file, a shipped robot ({', '.join(shipped)}) nor "
            f"an example-robot-data name; run 'evtele robots' to list the names"
        )
    try:
        wrapper = erd.load(name)
    except Exception as err:
        raise RobotLoadError(
            f"example-robot-data could not load {name!r} ({type(err).__name__}: "
            f"{str(err).splitlines()[0] if str(err) else ''}); check its installation"
        ) from err
    return wrapper.model, wrapper.visual_model, wrapper.collision_model


def _lock_joints(
    model: pin.Model,
    vis: pin.GeometryModel | None,
    col: pin.GeometryModel | None,
    locks: tuple[str, ...],
    name: str,
) -> tuple[pin.Model, pin.GeometryModel | None, pin.GeometryModel | None]:
    ids = []
    for j in locks:
        if not model.existJointName(j):
            raise RobotLoadError(f"robot {name!r} has no joint {j!r} to lock")
        ids.append(model.getJointId(j))
    q0 = pin.neutral(model)
    geoms = [g for g in (vis, col) if g is not None]
    if geoms:
        red, geoms_red = pin.buildReducedModel(model, geoms, ids, q0)
        it = iter(geoms_red)
        vis_r = next(it) if vis is not None else None
        col_r = next(it) if col is not None else None
        return red, vis_r, col_r
    return pin.buildReducedModel(model, ids, q0), None, None


# --------------------------------------------------------------- measurements
class Measurement(ABC):
    """Measurement model ``y = h(x) + w`` of eq. (2), with Jacobian ``H = dh/dx``."""

    ny: int

    @abstractmethod
    def h(self, x: np.ndarray) -> np.ndarray:
        """``[ny]`` noise-free measurement of state ``x [nx]``."""

    @abstractmethod
    def jacobian(self, x: np.ndarray) -> np.ndarray:
        """``[ny, nx]`` Jacobian ``dh/dx`` at ``x``."""


@dataclass(eq=False)
class JointPositionMeasurement(Measurement):
    """The paper's sensor: the joint positions, ``y = q + w``. Linear."""

    robot: RobotModel

    def __post_init__(self) -> None:
        self.ny = self.robot.nq
        H = np.zeros((self.robot.nq, self.robot.nx))
        H[:, : self.robot.nq] = np.eye(self.robot.nq)
        H.setflags(write=False)
        self._H = H

    def h(self, x: np.ndarray) -> np.ndarray:
        return np.array(x[: self.robot.nq], dtype=float)

    def jacobian(self, x: np.ndarray) -> np.ndarray:
        return self._H


@dataclass(eq=False)
class EndEffectorPositionMeasurement(Measurement):
    """World position of the end-effector from forward kinematics. Nonlinear."""

    robot: RobotModel

    def __post_init__(self) -> None:
        self.ny = 3

    def h(self, x: np.ndarray) -> np.ndarray:
        return self.robot.ee_position(x[: self.robot.nq])

    def jacobian(self, x: np.ndarray) -> np.ndarray:
        H = np.zeros((3, self.robot.nx))
        H[:, : self.robot.nq] = self.robot.ee_jacobian(x[: self.robot.nq])
        return H
