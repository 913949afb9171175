"""Task files: everything about one scenario in one TOML file.

``robots/<robot>/<task>.toml`` holds the model, the sampling time, the
duration, start and goal, the noise and its schedule, the costs, the
thresholds, the replanning period and the solver settings. Every key is
checked: an unknown or misspelt key, a missing key, a negative threshold or a
vector of the wrong dimension is a :class:`~evtele.errors.ConfigError` whose
one-line message names the file and the key.

Without a task file, :func:`default_task` builds a reach task for any robot in
scope (see its docstring), so that ``evtele run --robot NAME`` works with one
flag.
"""

from __future__ import annotations

import difflib
import math
import os
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from evtele.errors import ConfigError, EvteleError
from evtele.robot import SHIPPED_ROBOTS_DIR, JointFriction, RobotModel, load_robot
from evtele.transport.link import LinkSettings

__all__ = [
    "Task",
    "NoiseWindow",
    "load_task",
    "override_raw",
    "task_keys",
    "default_task",
    "find_tasks",
    "check_within_limits",
    "episode_log_bytes",
    "SCHEMA",
]


@dataclass(frozen=True)
class NoiseWindow:
    """Process-noise STD multiplied by ``scale`` for ``start_s <= t < end_s``."""

    start_s: float
    end_s: float
    scale: float
    robot_knows: bool = True


@dataclass(frozen=True)
class Task:
    """A complete scenario. Vectors are tuples so a Task is hashable and frozen."""

    name: str
    robot: str  # a name or path that load_robot accepts
    ts_s: float
    integrator: str
    duration_s: float
    x0: tuple[float, ...]
    x_goal: tuple[float, ...]
    process_std: tuple[float, ...]
    measurement: str
    measurement_std: tuple[float, ...]
    initial_std: tuple[float, ...]
    noise_windows: tuple[NoiseWindow, ...]
    control_weight: tuple[float, ...]
    terminal_weights: tuple[float, ...]
    delta_est: float
    delta_ctrl: float
    divergence: str
    replan_period_s: float
    control_law: str
    solver: dict = field(default_factory=dict, hash=False)
    u_max: tuple[float, ...] | None = None
    state_weights: tuple[float, ...] | None = None  # running (x - x_goal) weights; None: 0
    float_format: str = "float32"
    link: LinkSettings | None = None  # the [link] section; None: ideal on memory, timed on CAN
    security: dict = field(default_factory=dict, hash=False)  # [security] table, see SCHEMA
    policy_encoding: str = "auto"  # evtele.policy_codec.DEFAULT_POLICY_ENCODING
    policy_tolerance: float = 1e-4  # evtele.policy_codec.DEFAULT_POLICY_TOLERANCE
    # [friction]: joint friction (evtele.robot.JointFriction); None: none
    friction_viscous: tuple[float, ...] | None = None
    friction_coulomb: tuple[float, ...] | None = None
    friction_smoothing_velocity: float = 0.01
    friction_in_model: bool = False  # False: the plant only; True: every model too
    j_pi: str = "nominal"  # [control] j_pi: the control trigger's J_pi (J_PI_KINDS)
    source: str = ""
    description: str = ""

    @property
    def n_steps(self) -> int:
        """K, the number of steps of the episode."""
        return int(round(self.duration_s / self.ts_s))

    @property
    def replan_every(self) -> int:
        """Decision period in steps (the paper: 100 steps = 1 s)."""
        return max(1, int(round(self.replan_period_s / self.ts_s)))

    def load_robot(self) -> RobotModel:
        """The robot the estimator, the predictors and the controller use (with the
        task's friction only if ``friction_in_model``)."""
        robot = load_robot(
            self.robot,
            ts_s=self.ts_s,
            integrator=self.integrator,  # type: ignore[arg-type]
            u_max=None if self.u_max is None else np.asarray(self.u_max),
        )
        return robot.with_options(friction=self.friction()) if self.friction_in_model else robot

    def friction(self) -> JointFriction | None:
        """The ``[friction]`` section as a :class:`~evtele.robot.JointFriction`, or None."""
        if self.friction_viscous is None and self.friction_coulomb is None:
            return None
        n = len(self.friction_viscous or self.friction_coulomb or ())
        zero = (0.0,) * n
        return JointFriction(
            np.asarray(self.friction_viscous or zero),
            np.asarray(self.friction_coulomb or zero),
            self.friction_smoothing_velocity,
        )

    def plant_robot(self, model: RobotModel) -> RobotModel:
        """The true system's robot: ``model`` with the task's friction (if any)."""
        fr = self.friction()
        return model if fr is None or self.friction_in_model else model.with_options(friction=fr)

    def with_overrides(self, **kw: Any) -> Task:
        """A copy with some fields replaced (``None`` values are ignored), re-validated."""
        kw = {k: v for k, v in kw.items() if v is not None}
        t = replace(self, **kw)
        _validate_numbers(t, t.source or t.name)
        return t


# key -> (required, kind). kind: "float", "int", "str", "bool", "vec", "table", "list"
SCHEMA: dict[str, dict[str, tuple[bool, str]]] = {
    "task": {"name": (True, "str"), "description": (False, "str")},
    "robot": {
        "model": (True, "str"),
        "ts_s": (True, "float"),
        "integrator": (False, "str"),
        "u_max": (False, "vec"),
    },
    "scenario": {
        "duration_s": (True, "float"),
        "x0": (True, "vec"),
        "x_goal": (True, "vec"),
    },
    "noise": {
        "process_std": (True, "vec"),
        "measurement": (False, "str"),
        "measurement_std": (True, "vec"),
        "initial_std": (True, "vec"),
        "windows": (False, "list"),
    },
    "cost": {
        "control_weight": (True, "vec"),
        "terminal_weights": (True, "vec"),
        "state_weights": (False, "vec"),
    },
    "triggers": {
        "delta_est": (True, "float"),
        "delta_ctrl": (True, "float"),
        "divergence": (False, "str"),
    },
    "control": {
        "replan_period_s": (True, "float"),
        "law": (False, "str"),
        "j_pi": (False, "str"),
    },
    "solver": {
        "max_iters": (False, "int"),
        "tol_rel_cost": (False, "float"),
        "tol_grad": (False, "float"),
        "reg_init": (False, "float"),
    },
    "wire": {
        "float_format": (False, "str"),
        "policy_encoding": (False, "str"),
        "policy_tolerance": (False, "float"),
    },
    "link": {
        "model": (False, "str"),
        "latency_s": (False, "float"),
        "jitter_s": (False, "float"),
        "loss": (False, "float"),
        "burst_length": (False, "float"),
        "seed": (False, "int"),
        "segment_steps": (False, "int"),
    },
    # joint friction, a torque term Pinocchio's ABA does not have (evtele.robot.JointFriction)
    "friction": {
        "viscous": (False, "vec"),
        "coulomb": (False, "vec"),
        "smoothing_velocity": (False, "float"),
        "in_model": (False, "bool"),
    },
    # issue 11: keys, plausibility limits, watchdog (evtele.security, evtele.control.safe)
    "security": {
        "key_file": (False, "str"),
        "max_gain": (False, "float"),
        "max_offset": (False, "float"),
        "watchdog_silence_s": (False, "float"),
        "damping_time_s": (False, "float"),
    },
}
# [link] key -> LinkSettings field
_LINK_KEYS = {
    "model": "kind",
    "latency_s": "latency_s",
    "jitter_s": "jitter_s",
    "loss": "loss",
    "burst_length": "burst_length",
    "seed": "seed",
    "segment_steps": "segment_steps",
}
#: [security] keys whose value must be a finite number > 0
SECURITY_POSITIVE = ("max_gain", "max_offset", "watchdog_silence_s", "damping_time_s")
#: [control] j_pi: "nominal", the deterministic rollout from the predicted mean (the
#: default, eq. (9) certainty-equivalent); "sigma_points", the mean of J_pi over the
#: 2 nx sigma points of the predicted belief (its expectation, exact to second order).
J_PI_KINDS = ("nominal", "sigma_points")
_WINDOW_KEYS = {"start_s": "float", "end_s": "float", "scale": "float", "robot_knows": "bool"}


def _err(src: str, key: str, what: str) -> ConfigError:
    return ConfigError(f"task {src}: {key}: {what}")


def _suggest(key: str, options) -> str:
    m = difflib.get_close_matches(key, list(options), n=1)
    return f"; did you mean {m[0]!r}?" if m else f"; allowed: {', '.join(sorted(options))}"


def _check_kind(src: str, key: str, value: Any, kind: str) -> Any:
    if kind == "float":
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise _err(src, key, f"must be a number, got {value!r}")
        return float(value)
    if kind == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise _err(src, key, f"must be an integer, got {value!r}")
        return int(value)
    if kind == "str":
        if not isinstance(value, str):
            raise _err(src, key, f"must be a string, got {value!r}")
        return value
    if kind == "bool":
        if not isinstance(value, bool):
            raise _err(src, key, f"must be true or false, got {value!r}")
        return value
    if kind == "vec":
        if isinstance(value, int | float) and not isinstance(value, bool):
            return (float(value),)
        if not isinstance(value, list) or not all(
            isinstance(v, int | float) and not isinstance(v, bool) for v in value
        ):
            raise _err(src, key, f"must be a number or a list of numbers, got {value!r}")
        return tuple(float(v) for v in value)
    if kind == "list":
        if not isinstance(value, list):
            raise _err(src, key, "must be an array of tables ([[noise.windows]])")
        return value
    raise AssertionError(kind)


def _parse(raw: dict, src: str) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for sec in raw:
        if sec not in SCHEMA:
            raise _err(src, sec, "unknown section" + _suggest(sec, SCHEMA))
        if not isinstance(raw[sec], dict):
            raise _err(src, sec, "must be a table, e.g. [" + sec + "]")
    for sec, keys in SCHEMA.items():
        table = raw.get(sec, {})
        for key in table:
            if key not in keys:
                raise _err(src, f"{sec}.{key}", "unknown key" + _suggest(key, keys))
        for key, (required, kind) in keys.items():
            if key not in table:
                if required:
                    raise _err(src, f"{sec}.{key}", f"missing (required {kind})")
                continue
            out[f"{sec}.{key}"] = _check_kind(src, f"{sec}.{key}", table[key], kind)
    windows = []
    for i, w in enumerate(out.get("noise.windows", [])):
        if not isinstance(w, dict):
            raise _err(src, f"noise.windows[{i}]", "must be a table")
        for key in w:
            if key not in _WINDOW_KEYS:
                raise _err(
                    src, f"noise.windows[{i}].{key}", "unknown key" + _suggest(key, _WINDOW_KEYS)
                )
        for key in ("start_s", "end_s", "scale"):
            if key not in w:
                raise _err(src, f"noise.windows[{i}].{key}", "missing (required float)")
        vals = {
            k: _check_kind(src, f"noise.windows[{i}].{k}", v, _WINDOW_KEYS[k]) for k, v in w.items()
        }
        windows.append(NoiseWindow(**vals))
    out["noise.windows"] = tuple(windows)
    return out


def _expand(src: str, key: str, vec: tuple[float, ...], n: int) -> tuple[float, ...]:
    if len(vec) == 1:
        return vec * n
    if len(vec) != n:
        raise _err(src, key, f"has {len(vec)} values, the robot needs {n} (or one for all)")
    return vec


def _validate_numbers(t: Task, src: str) -> None:
    for key, v in (("triggers.delta_est", t.delta_est), ("triggers.delta_ctrl", t.delta_ctrl)):
        if not (v >= 0) or not math.isfinite(v):
            raise _err(src, key, f"must be a finite number >= 0 (0 means periodic), got {v}")
    for key, vec in (("scenario.x0", t.x0), ("scenario.x_goal", t.x_goal)):
        bad = [v for v in vec if not math.isfinite(v)]
        if bad:
            raise _err(src, key, f"must be finite numbers, got {bad[0]}")
    if t.u_max is not None:
        bad = [v for v in t.u_max if not (v > 0)]  # inf = no limit
        if bad:
            raise _err(src, "robot.u_max", f"must be > 0 (inf for no limit), got {bad[0]}")
    for key, v in t.solver.items():
        lo = 1 if key == "max_iters" else 0
        if not (isinstance(v, int | float) and math.isfinite(v) and v >= lo):
            raise _err(src, f"solver.{key}", f"must be a finite number >= {lo}, got {v}")
    for key, v in (
        ("robot.ts_s", t.ts_s),
        ("scenario.duration_s", t.duration_s),
        ("control.replan_period_s", t.replan_period_s),
    ):
        if not (v > 0) or not math.isfinite(v):
            raise _err(src, key, f"must be > 0, got {v}")
    if t.duration_s < t.ts_s:
        raise _err(
            src, "scenario.duration_s", f"{t.duration_s} is shorter than one step ts_s={t.ts_s}"
        )
    for key, vec, strict in (
        ("noise.process_std", t.process_std, False),
        ("noise.measurement_std", t.measurement_std, True),
        ("noise.initial_std", t.initial_std, True),
        ("cost.control_weight", t.control_weight, False),
        ("cost.terminal_weights", t.terminal_weights, False),
        ("cost.state_weights", t.state_weights or (), False),
    ):
        bad = [v for v in vec if not (v > 0 if strict else v >= 0) or not math.isfinite(v)]
        if bad:
            raise _err(src, key, f"must be {'> 0' if strict else '>= 0'} and finite, got {bad[0]}")
    if t.integrator not in ("euler", "rk4"):
        raise _err(src, "robot.integrator", f"{t.integrator!r} is unknown; use 'euler' or 'rk4'")
    if t.control_law not in ("predicted", "estimated"):
        raise _err(
            src,
            "control.law",
            f"{t.control_law!r} is unknown; use 'predicted' (19) or 'estimated' (20)",
        )
    if t.measurement not in ("joint_positions", "ee_position"):
        raise _err(
            src,
            "noise.measurement",
            f"{t.measurement!r} is unknown; use 'joint_positions' or 'ee_position'",
        )
    if t.float_format not in ("float32", "float64"):
        raise _err(
            src, "wire.float_format", f"{t.float_format!r} is unknown; use 'float32' or 'float64'"
        )
    from evtele.policy_codec import check_encoding_name

    try:
        check_encoding_name(t.policy_encoding)
    except EvteleError as err:
        raise _err(src, "wire.policy_encoding", str(err)) from None
    if not (math.isfinite(t.policy_tolerance) and t.policy_tolerance >= 0):
        raise _err(src, "wire.policy_tolerance", f"must be >= 0, got {t.policy_tolerance}")
    for key, fvec in (
        ("friction.viscous", t.friction_viscous),
        ("friction.coulomb", t.friction_coulomb),
    ):
        bad = [v for v in fvec or () if not (v >= 0) or not math.isfinite(v)]
        if bad:
            raise _err(src, key, f"must be >= 0 and finite (N m s/rad, N m), got {bad[0]}")
    vs = t.friction_smoothing_velocity
    if not (vs > 0) or not math.isfinite(vs):
        raise _err(src, "friction.smoothing_velocity", f"must be > 0 (rad/s), got {vs}")
    if t.j_pi not in J_PI_KINDS:
        raise _err(src, "control.j_pi", f"{t.j_pi!r} is unknown; use one of {list(J_PI_KINDS)}")
    from evtele.divergence import DIVERGENCES

    if t.divergence not in DIVERGENCES:
        raise _err(
            src,
            "triggers.divergence",
            f"{t.divergence!r} is unknown; use one of {sorted(DIVERGENCES)}",
        )
    for sec_key in SECURITY_POSITIVE:
        sv = t.security.get(sec_key)
        if sv is not None and (not (sv > 0) or not math.isfinite(sv)):
            raise _err(src, f"security.{sec_key}", f"must be a finite number > 0, got {sv}")
    for i, w in enumerate(t.noise_windows):
        key = f"noise.windows[{i}]"
        for name in ("start_s", "end_s", "scale"):
            v = getattr(w, name)
            if not math.isfinite(v) or v < 0:
                raise _err(src, f"{key}.{name}", f"must be a finite number >= 0, got {v}")
        if w.end_s < w.start_s:
            raise _err(src, key, f"end_s={w.end_s} is before start_s={w.start_s}")
    _check_memory(t, src)


#: Share of the available memory an episode's log may take.
MEMORY_SHARE = 0.5


def episode_log_bytes(t: Task) -> int:
    """Bytes of the arrays :func:`~evtele.sim.episode.run_closed_loop` allocates for ``t``:
    per step two ``[nx, nx]`` covariances, five state-sized rows, input and measurement."""
    nx = len(t.x0)
    nu = max(1, nx // 2)
    ny = len(t.measurement_std)
    per_step = 8 * (2 * nx * nx + 5 * nx + nu + ny + 8)
    return int(t.n_steps * per_step)


def _available_memory() -> int | None:
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, AttributeError):
        return None


def _check_memory(t: Task, src: str) -> None:
    need = episode_log_bytes(t)
    avail = _available_memory()
    if avail is not None and need > MEMORY_SHARE * avail:
        longest = t.duration_s * MEMORY_SHARE * avail / need
        raise _err(
            src,
            "scenario.duration_s",
            f"{t.duration_s:g} s ({t.n_steps} steps) needs {need / 1e9:.3g} GB for the episode "
            f"log, more than half of the {avail / 1e9:.3g} GB available; use at most "
            f"{longest:.4g} s",
        )


def check_within_limits(t: Task, robot: RobotModel, src: str) -> None:
    """Start and goal positions inside the robot's URDF joint limits (where it has any)."""
    lo, hi = robot.position_limits()
    names = robot.joint_names_q()
    for key, vec in (("scenario.x0", t.x0), ("scenario.x_goal", t.x_goal)):
        q = np.asarray(vec[: robot.nq], dtype=float)
        tol = 1e-9 * np.maximum(1.0, np.abs(q))
        out = np.flatnonzero((q < lo - tol) | (q > hi + tol))
        if out.size:
            i = int(out[0])
            raise _err(
                src,
                key,
                f"joint {names[i]!r} = {q[i]:g} is outside its URDF limits "
                f"[{lo[i]:g}, {hi[i]:g}]; choose a position inside them",
            )


def _link_settings(src: str, v: dict[str, Any]) -> LinkSettings | None:
    given = {field: v[f"link.{key}"] for key, field in _LINK_KEYS.items() if f"link.{key}" in v}
    if not given:
        return None
    try:
        return LinkSettings(**given)
    except ConfigError as err:
        raise _err(src, "link", str(err)) from err


def _resolve_robot(model: str, base: Path | None) -> str:
    if model.endswith(".urdf") and base is not None and not Path(model).is_absolute():
        return str((base / model).resolve())
    return model


def override_raw(raw: dict, overrides: Mapping[str, Any], src: str) -> dict:
    """``raw`` (a parsed task file) with dotted keys (``"noise.measurement_std"``) set.

    Only keys of :data:`SCHEMA` are accepted; the values are then checked by
    :func:`load_task` exactly as if the file held them.
    """
    out = {sec: dict(t) if isinstance(t, dict) else t for sec, t in raw.items()}
    for dotted, value in overrides.items():
        sec, _, key = dotted.partition(".")
        if sec not in SCHEMA or not key:
            hint = _suggest(dotted, task_keys())
            raise _err(src, dotted, "unknown task key; use section.key" + hint)
        if key not in SCHEMA[sec]:
            raise _err(src, dotted, "unknown task key" + _suggest(dotted, task_keys()))
        table = out.setdefault(sec, {})
        if isinstance(table, dict):
            table[key] = value
    return out


def task_keys() -> list[str]:
    """Every task-file key in dotted form, ``section.key``."""
    return [f"{sec}.{k}" for sec, ks in SCHEMA.items() for k in ks]


def load_task(path: str | Path, overrides: Mapping[str, Any] | None = None) -> Task:
    """Read and validate a task file; errors name the file and the key.

    ``overrides`` replaces values of the file by dotted key (see :func:`override_raw`).
    """
    p = Path(path)
    src = str(p)
    if not p.is_file():
        raise ConfigError(
            f"task file {src!r} does not exist; run 'evtele robots' to list the shipped tasks"
        )
    try:
        raw = tomllib.loads(p.read_text(encoding="utf-8"))
    except UnicodeDecodeError as err:
        raise ConfigError(
            f"task {src}: not UTF-8 text (byte {err.start}: {err.reason}); save it as UTF-8"
        ) from err
    except OSError as err:
        raise ConfigError(f"task {src}: cannot be read ({err.strerror}); check the file") from err
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"task {src}: not valid TOML ({err}); fix the syntax") from err
    if overrides:
        raw = override_raw(raw, overrides, src)
    v = _parse(raw, src)
    robot_name = _resolve_robot(v["robot.model"], p.parent)
    if not (v["robot.ts_s"] > 0) or not math.isfinite(v["robot.ts_s"]):
        raise _err(src, "robot.ts_s", f"must be > 0, got {v['robot.ts_s']}")
    try:
        robot = load_robot(
            robot_name, ts_s=v["robot.ts_s"], integrator=v.get("robot.integrator", "euler")
        )
    except EvteleError as err:
        raise ConfigError(f"task {src}: robot.model: {err}") from err
    nx, nq, nu = robot.nx, robot.nq, robot.nu
    ny = nq if v.get("noise.measurement", "joint_positions") == "joint_positions" else 3
    t = Task(
        name=v["task.name"],
        description=v.get("task.description", ""),
        robot=robot_name,
        ts_s=v["robot.ts_s"],
        integrator=v.get("robot.integrator", "euler"),
        u_max=_expand(src, "robot.u_max", v["robot.u_max"], nu) if "robot.u_max" in v else None,
        duration_s=v["scenario.duration_s"],
        x0=_exact(src, "scenario.x0", v["scenario.x0"], nx),
        x_goal=_exact(src, "scenario.x_goal", v["scenario.x_goal"], nx),
        process_std=_expand(src, "noise.process_std", v["noise.process_std"], nx),
        measurement=v.get("noise.measurement", "joint_positions"),
        measurement_std=_expand(src, "noise.measurement_std", v["noise.measurement_std"], ny),
        initial_std=_expand(src, "noise.initial_std", v["noise.initial_std"], nx),
        noise_windows=v["noise.windows"],
        control_weight=_expand(src, "cost.control_weight", v["cost.control_weight"], nu),
        terminal_weights=_expand(src, "cost.terminal_weights", v["cost.terminal_weights"], nx),
        state_weights=(
            _expand(src, "cost.state_weights", v["cost.state_weights"], nx)
            if "cost.state_weights" in v
            else None
        ),
        delta_est=v["triggers.delta_est"],
        delta_ctrl=v["triggers.delta_ctrl"],
        divergence=v.get("triggers.divergence", "kl"),
        replan_period_s=v["control.replan_period_s"],
        control_law=v.get("control.law", "predicted"),
        solver={k.split(".", 1)[1]: val for k, val in v.items() if k.startswith("solver.")},
        float_format=v.get("wire.float_format", "float32"),
        link=_link_settings(src, v),
        security=_security(v, p.parent),
        policy_encoding=v.get("wire.policy_encoding", "auto"),
        policy_tolerance=v.get("wire.policy_tolerance", 1e-4),
        friction_viscous=(
            _expand(src, "friction.viscous", v["friction.viscous"], nu)
            if "friction.viscous" in v
            else None
        ),
        friction_coulomb=(
            _expand(src, "friction.coulomb", v["friction.coulomb"], nu)
            if "friction.coulomb" in v
            else None
        ),
        friction_smoothing_velocity=v.get("friction.smoothing_velocity", 0.01),
        friction_in_model=v.get("friction.in_model", False),
        j_pi=v.get("control.j_pi", "nominal"),
        source=src,
    )
    _validate_numbers(t, src)
    check_within_limits(t, robot, src)
    return t


def _security(v: dict[str, Any], base: Path) -> dict[str, Any]:
    """The [security] table; a relative ``key_file`` is relative to the task file."""
    sec = {k.split(".", 1)[1]: val for k, val in v.items() if k.startswith("security.")}
    if "key_file" in sec:
        key = Path(sec["key_file"]).expanduser()
        sec["key_file"] = str(key if key.is_absolute() else (base / key).resolve())
    return sec


def _exact(src: str, key: str, vec: tuple[float, ...], n: int) -> tuple[float, ...]:
    if len(vec) != n:
        raise _err(src, key, f"has {len(vec)} values, the robot's state (q, v) has {n}")
    return vec


def default_task(robot_name: str, **overrides: Any) -> Task:
    """A documented default reach task for any robot in scope.

    - start: the neutral configuration (all joints at 0, or the URDF's
      neutral), moved into the joint's position limits where it lies outside
      them, at rest;
    - goal: every joint moved by +0.5 rad (or +0.1 m for a prismatic joint),
      or by -0.5 rad (-0.1 m) when + would leave the joint's limits, or to the
      farther limit when neither fits, at rest. Position limits are kept 5 %
      of the range inside the URDF's; a joint whose limits are equal (URDF's
      "unspecified" 0, 0) or whose range is not finite counts as unlimited.
      Mimic joints are independent joints in the model (Pinocchio loads them
      unconstrained) and get their own goal;
    - torque limits from the URDF (effort 0 = none);
    - duration 3 s, replanning every 0.5 s, Ts = 0.01 s;
    - noise scaled to the robot: process STD 2e-4 on every state (as in the
      paper), joint-angle measurement STD 0.01, the paper's 50x window over the
      middle third of the episode;
    - if the URDF's torque limits cannot hold that start against gravity
      (Baxter), the start is instead the configuration, of 200 seeded samples
      inside the limits, with the smallest gravity load;
    - costs: the paper's weights -- 1e-4 u'u per step, terminal 1e4 on each
      joint angle and 1e3 on each velocity -- plus a running state cost of 1 on
      each joint-angle error and 0.01 on each velocity per step. Without it
      (the paper's arm has none), a robot under gravity with only a terminal
      cost and cheap torques has many wild local optima, and iLQG from a
      gravity-holding guess finds one with planned velocities of 100 rad/s;
    - thresholds delta_est = 10, delta_ctrl = 1e-6 (the paper's);
    - a robot that gravity does not load (it moves in the horizontal plane:
      zero gravity torque at the start and the goal, e.g. asr_twodof) applies
      the policy's feedback to its own estimate, law (20)
      ``u_k = pi(k, x_hat_{k|k})``; the others the predicted state, law (19),
      as the shipped tasks do. Under (19) the robot gets no feedback on its own
      deviation between two estimates; with no restoring force (no gravity,
      no damping) a velocity error then persists, and the KL trigger (13) does
      not report it: the predictor's covariance, inherited from the last
      estimate (sent at the end of the noise window, with its large velocity
      variance), grows as fast as the drift, and only the log-det term of (13)
      grows, like log t. asr_twodof then ended 12-25 % of the start-goal
      distance away (3 of 10 runs of the 5-seed check at 3 s and 10 s). Law
      (20) is not the default for all robots: on Baxter and panda_collision
      the policy's feedback on the robot's own estimate drives the estimate
      away from the predictor within a few steps (Fact 1 fails in a 0.3 s run).
      With delta_est = 0 the two laws give the same inputs bit for bit.
    """
    robot = load_robot(robot_name)
    q0, qg = _default_start_goal(robot)
    nv, nq = robot.nv, robot.nq
    duration = 3.0
    t = Task(
        name=f"{robot.name}-default-reach",
        description="default reach task built from the model (see evtele.sim.task.default_task)",
        robot=robot_name,
        ts_s=0.01,
        integrator="euler",
        duration_s=duration,
        x0=tuple(np.concatenate([q0, np.zeros(nv)]).tolist()),
        x_goal=tuple(np.concatenate([qg, np.zeros(nv)]).tolist()),
        process_std=(2e-4,) * (nq + nv),
        measurement="joint_positions",
        measurement_std=(0.01,) * nq,
        initial_std=(1e-4,) * (nq + nv),
        noise_windows=(NoiseWindow(duration / 3, 2 * duration / 3, 50.0, True),),
        control_weight=(1e-4,) * nv,
        terminal_weights=(1e4,) * nq + (1e3,) * nv,
        state_weights=(1.0,) * nq + (0.01,) * nv,
        delta_est=10.0,
        delta_ctrl=1e-6,
        divergence="kl",
        replan_period_s=0.5,
        control_law="estimated" if _unloaded(robot, q0, qg) else "predicted",
        solver={"max_iters": 20},
        source=f"default:{robot_name}",
    )
    return t.with_overrides(**overrides)


def _default_start_goal(robot: RobotModel) -> tuple[np.ndarray, np.ndarray]:
    """Start and goal configurations ``[nq]`` of :func:`default_task` (see there)."""
    q0 = robot.neutral_state()[: robot.nq]
    lo = np.asarray(robot.model.lowerPositionLimit, dtype=float)
    hi = np.asarray(robot.model.upperPositionLimit, dtype=float)
    step = np.full(robot.nq, 0.5)
    for jid in range(1, robot.model.njoints):
        j = robot.model.joints[jid]
        if "Prismatic" in j.shortname() or j.shortname().startswith("JointModelP"):
            step[j.idx_q : j.idx_q + j.nq] = 0.1
    with np.errstate(over="ignore", invalid="ignore"):  # +-DBL_MAX limits: range is inf
        span = hi - lo
    bounded = (span > 0) & np.isfinite(span)
    a = np.where(bounded, lo + 0.05 * span, -np.inf)
    b = np.where(bounded, hi - 0.05 * span, np.inf)
    # Neutral is 0 for every revolute joint even where 0 is outside the limits
    # (panda joint 4, allegro's thumb): a start there is not a pose of the robot.
    q0 = np.clip(q0, a, b)
    q0 = _holdable_start(robot, q0, a, b)
    up, down = q0 + step, q0 - step
    farther = np.where(b - q0 >= q0 - a, b, a)
    qg = np.where(up <= b, up, np.where(down >= a, down, farther))
    return q0, qg


def _unloaded(robot: RobotModel, *qs: np.ndarray) -> bool:
    """Gravity exerts no torque at any of ``qs`` (a robot in the horizontal plane)."""
    return all(float(np.max(np.abs(robot.gravity_torque(q)), initial=0.0)) < 1e-9 for q in qs)


def _gravity_load(robot: RobotModel, q: np.ndarray) -> float:
    """Largest ratio of holding torque against gravity to torque limit."""
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.abs(robot.gravity_torque(q)) / robot.u_max
    return float(np.nanmax(r)) if r.size else 0.0


def _holdable_start(
    robot: RobotModel, q0: np.ndarray, a: np.ndarray, b: np.ndarray, *, n_tries: int = 200
) -> np.ndarray:
    """``q0`` if its torque limits can hold it against gravity (with a 10 % margin),
    else the seeded sample inside the limits whose gravity load is smallest.

    The neutral pose of some arms (Baxter: shoulder outstretched) needs more
    holding torque than the URDF allows, and no controller can keep it.
    """
    if _gravity_load(robot, q0) <= 0.9:
        return q0
    rng = np.random.default_rng(0)
    lo = np.where(np.isfinite(a), a, q0 - np.pi)
    hi = np.where(np.isfinite(b), b, q0 + np.pi)
    best, best_load = q0, _gravity_load(robot, q0)
    for _ in range(n_tries):
        q = rng.uniform(lo, hi)
        load = _gravity_load(robot, q)
        if load < best_load:
            best, best_load = q, load
    return best


def find_tasks(root: Path = SHIPPED_ROBOTS_DIR) -> dict[str, list[Path]]:
    """Shipped task files per robot folder."""
    out: dict[str, list[Path]] = {}
    if root.is_dir():
        for d in sorted(root.iterdir()):
            tasks = sorted(d.glob("*.toml"))
            if tasks:
                out[d.name] = tasks
    return out
