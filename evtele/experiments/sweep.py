"""Monte-Carlo sweeps over any task keys (Sec. IV-D): ``evtele sweep``.

    evtele sweep --task FILE --param delta_est --values 0,0.5,1,2 --runs 50 [--jobs N] --out DIR
    evtele sweep --robot NAME --param noise.measurement_std --values 0.005,0.01
                 --param triggers.delta_est --values 2,10 --runs 20 --out DIR
                 [--scheduler ADDRESS | --scheduler local:N]

Each ``--param KEY --values V1,V2,...`` pair adds an axis; the sweep runs every
point of the grid for every seed ``seed0 .. seed0+runs-1``. ``KEY`` is a task-file
key in dotted form (``section.key`` of :data:`evtele.sim.task.SCHEMA`; a bare key
that only one section has, such as ``delta_est``, also works). The values are
TOML values (``0.01``, ``"kl"`` or plain ``kl``, ``[0.01, 0.02]``) and are checked
exactly as a task file's would be. The output folder holds

- ``episodes/<key>.json``: one record per finished episode (resumable; see
  :mod:`evtele.experiments.store`);
- ``results.csv``: one row per episode (the swept keys, then
  :data:`~evtele.experiments.tables.RESULT_COLUMNS`);
- ``aggregated.csv``: per grid point, ``n_runs`` (episodes averaged) and
  ``n_failed`` (episodes of the point that failed and are not in the averages),
  mean and standard error over the runs of R_est, P_est, R_ctrl, P_ctrl, final
  error and bytes, the largest d_est and d_ctrl seen, and whether Facts 1 and 2
  held in every run;
- ``sweep.log``: one line per invocation (episodes total / skipped / run / failed).
"""

from __future__ import annotations

import itertools
import math
import subprocess
import sys
import time
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

from evtele.errors import ConfigError
from evtele.experiments.metrics import AGGREGATED_METRICS, aggregate
from evtele.experiments.runner import RunStats, run_episodes
from evtele.experiments.store import EpisodeKey, EpisodeStore, summary_of, task_fingerprint
from evtele.experiments.tables import RESULT_COLUMNS, result_row, write_csv
from evtele.transport.config import guarantees_held

__all__ = [
    "PARAMS",
    "THRESHOLD_KEYS",
    "Axis",
    "SweepResult",
    "parse_values",
    "parse_axis",
    "resolve_param",
    "sweep_keys",
    "variant_task",
    "run_sweep",
    "load_summaries",
    "aggregated_rows",
    "aggregated_columns",
    "check_runs",
    "resolve_task",
    "print_table",
    "sweep_main",
]

PARAMS = ("delta_est", "delta_ctrl")
#: Task keys that an :class:`EpisodeKey` carries in its own fields.
THRESHOLD_KEYS = {"triggers.delta_est": "delta_est", "triggers.delta_ctrl": "delta_ctrl"}


@dataclass(frozen=True)
class Axis:
    """One ``--param KEY --values ...`` pair: a dotted task key and its values."""

    key: str
    values: tuple[Any, ...]

    @property
    def column(self) -> str:
        """Its column in the CSV files: ``delta_est`` for the thresholds, else the key."""
        return THRESHOLD_KEYS.get(self.key, self.key)


@dataclass
class SweepResult:
    stats: RunStats
    summaries: list[dict[str, Any]]  # one per stored episode, in grid order
    aggregated: dict[Any, dict[str, Any]]  # point (value, or tuple of values) -> aggregates
    results_csv: Path
    aggregated_csv: Path
    axes: tuple[Axis, ...] = ()


def parse_values(text: str, param: str = "value") -> list[float]:
    """``"0,0.5,1"`` -> ``[0.0, 0.5, 1.0]``; each value a finite number >= 0, no repeats."""
    parts = [p.strip() for p in str(text).split(",")]
    if not text or not any(parts):
        raise ConfigError(f"--values: give a comma-separated list of {param} values, e.g. 0,0.5,1")
    out: list[float] = []
    for p in parts:
        if not p:
            raise ConfigError(f"--values {text!r}: empty entry; use e.g. 0,0.5,1")
        try:
            v = float(p)
        except ValueError:
            raise ConfigError(f"--values {text!r}: {p!r} is not a number") from None
        if not math.isfinite(v) or v < 0:
            raise ConfigError(f"--values {text!r}: {param} must be finite and >= 0, got {p}")
        if v in out:
            raise ConfigError(f"--values {text!r}: {p} appears twice")
        out.append(v)
    return out


def resolve_param(name: str) -> str:
    """``--param`` name -> dotted task key (``delta_est`` -> ``triggers.delta_est``)."""
    import difflib

    from evtele.sim.task import task_keys

    known = task_keys()
    if name in known:
        return name
    if "." not in name:
        owners = [k for k in known if k.split(".", 1)[1] == name]
        if len(owners) == 1:
            return owners[0]
        if len(owners) > 1:
            raise ConfigError(f"--param {name!r} is ambiguous; use one of {', '.join(owners)}")
    near = difflib.get_close_matches(name, known, n=1)
    hint = f"did you mean {near[0]!r}?" if near else "use section.key of a task file"
    raise ConfigError(f"--param {name!r} is not a task key; {hint} (all: {', '.join(known)})")


def _split_top(text: str) -> list[str]:
    """Split at commas outside brackets and quotes: ``1,[2,3],"a,b"`` -> 3 items."""
    items, depth, quote, cur = [], 0, "", ""
    for ch in text:
        if quote:
            quote = "" if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            items.append(cur)
            cur = ""
            continue
        cur += ch
    items.append(cur)
    return [i.strip() for i in items]


def _toml_value(item: str) -> Any:
    try:
        return tomllib.loads(f"v = {item}")["v"]
    except tomllib.TOMLDecodeError:
        return item  # a bare word: a string (kl, float64, two_link_arm)


def parse_axis(key: str, text: str) -> Axis:
    """``--param KEY --values TEXT`` -> :class:`Axis` (values not yet checked by the task)."""
    dotted = resolve_param(key)
    if dotted in THRESHOLD_KEYS:
        return Axis(dotted, tuple(parse_values(text, THRESHOLD_KEYS[dotted])))
    items = _split_top(str(text))
    if not text or not any(items):
        raise ConfigError(f"--values for {dotted}: give a comma-separated list, e.g. 0.01,0.02")
    values: list[Any] = []
    for item in items:
        if not item:
            raise ConfigError(f"--values {text!r}: empty entry; use e.g. 0.01,0.02")
        v = _toml_value(item)
        if dotted == "robot.model" and isinstance(v, str) and Path(v).is_file():
            v = str(Path(v).resolve())  # a URDF path given relative to the current folder
        if v in values:
            raise ConfigError(f"--values {text!r}: {item} appears twice")
        values.append(v)
    return Axis(dotted, tuple(values))


def _as_axes(param, values, axes) -> tuple[Axis, ...]:
    if axes is None:
        if param is None or values is None:
            raise ConfigError("a sweep needs --param KEY --values V1,V2,...")
        axes = [(param, values)]
    out = []
    for a in axes:
        if isinstance(a, Axis):
            out.append(a)
        else:
            k, vs = a
            out.append(
                parse_axis(k, vs) if isinstance(vs, str) else Axis(resolve_param(k), tuple(vs))
            )
    seen = [a.key for a in out]
    for k in seen:
        if seen.count(k) > 1:
            raise ConfigError(f"--param {k} is given twice; give each key once")
    return tuple(out)


def variant_task(base, params: Mapping[str, Any] | Sequence[tuple[str, Any]]):
    """``base`` with the task-file keys ``params`` set, checked as a task file's values.

    The keys are applied to the file ``base`` was loaded from; the fields they
    change are then set on ``base`` (so its other overrides, e.g. ``--duration``,
    stay).
    """
    from evtele.sim.task import load_task

    params = dict(params)
    if not params:
        return base
    src = Path(base.source) if base.source else None
    if src is None or not src.is_file():
        raise ConfigError(
            f"--param {', '.join(params)}: the task {base.name!r} has no task file "
            f"({base.source or 'built in code'}); give --task FILE (copy a shipped reach.toml)"
        )
    plain, varied = load_task(src), load_task(src, overrides=params)
    changed = {
        f.name: getattr(varied, f.name)
        for f in fields(varied)
        if f.name != "source" and getattr(varied, f.name) != getattr(plain, f.name)
    }
    return replace(base, **changed).with_overrides()


def sweep_keys(
    task,
    param: str | None = None,
    values: Sequence[Any] | None = None,
    runs: int = 1,
    seed0: int = 0,
    *,
    axes=None,
) -> list[EpisodeKey]:
    """The episodes of a sweep: every grid point times seeds ``seed0 .. seed0+runs-1``."""
    keys, _ = _grid(task, _as_axes(param, values, axes), runs, seed0)
    return keys


def _grid(task, axes: Sequence[Axis], runs: int, seed0: int):
    """Keys of every grid point and seed, and the task of every distinct ``params``."""
    variants: dict[tuple, Any] = {}
    keys: list[EpisodeKey] = []
    for point in itertools.product(*(a.values for a in axes)):
        th = {"delta_est": task.delta_est, "delta_ctrl": task.delta_ctrl}
        params = {}
        for a, v in zip(axes, point, strict=True):
            if a.key in THRESHOLD_KEYS:
                th[THRESHOLD_KEYS[a.key]] = v
            else:
                params[a.key] = v
        probe = EpisodeKey(th["delta_est"], th["delta_ctrl"], seed0, params)
        if probe.params not in variants:
            variants[probe.params] = variant_task(task, params)
        variants[probe.params].with_overrides(**th)  # the thresholds checked as a file's
        keys.extend(
            EpisodeKey(th["delta_est"], th["delta_ctrl"], seed0 + i, probe.params)
            for i in range(runs)
        )
    return keys, variants


def load_summaries(task, keys: Sequence[EpisodeKey], out_dir: str | Path) -> list[dict[str, Any]]:
    """Episode summaries of the stored ``keys``, in the order given (missing ones left out).

    Each summary also holds the key's params under their dotted names.
    """
    store = EpisodeStore(out_dir, task_fingerprint(task))
    out = []
    for k in keys:
        if store.is_done(k):
            s = summary_of(store.load(k))
            s.update(dict(k.params))
            out.append(s)
    return out


def aggregated_columns(first: Sequence[str] = ()) -> list[str]:
    cols = list(first) + ["delta_est", "delta_ctrl", "n_runs", "n_failed"]
    for m in AGGREGATED_METRICS:
        cols += [f"{m}_mean", f"{m}_se"]
    return cols + [
        "max_d_est",
        "max_d_ctrl",
        "fact1_ok",
        "fact2_ok",
        "fact1_settled_ok",
        "predictors_agree",
        "desync_events",
    ]


def aggregated_rows(
    summaries: Sequence[dict[str, Any]],
    keys: Sequence[EpisodeKey] | None = None,
    param_keys: Sequence[str] = (),
) -> list[dict[str, Any]]:
    """One row per grid point (params, delta_est, delta_ctrl), sorted, with means and
    standard errors over its stored runs.

    ``n_runs`` counts the runs averaged; ``n_failed`` the episodes of the point in
    ``keys`` that have no record (they failed; a rerun retries them). A point
    whose every run failed still gets a row, with ``n_runs`` = 0 and empty metrics.
    """
    from evtele.experiments.store import _order

    def point(s) -> tuple:
        return (*(s.get(k) for k in param_keys), float(s["delta_est"]), float(s["delta_ctrl"]))

    def order(p: tuple) -> tuple:
        return tuple(_order(v) for v in p)

    groups: dict[tuple, list] = {}
    for s in summaries:
        groups.setdefault(point(s), []).append(s)
    expected: dict[tuple, int] = {}
    for k in keys or ():
        d = dict(k.params)
        p = (*(d.get(c) for c in param_keys), k.delta_est, k.delta_ctrl)
        expected[p] = expected.get(p, 0) + 1
    rows = []
    for p in sorted(set(groups) | set(expected), key=order):
        members = groups.get(p, [])
        if members:
            a = aggregate(members, lambda s: 0)[0]
        else:
            a = {"n_runs": 0}
        a["n_failed"] = max(0, expected.get(p, len(members)) - len(members))
        row = dict(zip(param_keys, p[: len(param_keys)], strict=True))
        row.update({"delta_est": p[-2], "delta_ctrl": p[-1], **a})
        rows.append(row)
    return rows


def check_runs(runs: int, seed0: int = 0, jobs: int = 0) -> None:
    if runs <= 0:
        raise ConfigError(f"--runs must be >= 1, got {runs}")
    if seed0 < 0:
        raise ConfigError(f"--seed0 must be >= 0, got {seed0}")
    if jobs < 0:
        raise ConfigError(f"--jobs must be >= 0 (0 = all cores), got {jobs}")


def _append_log(out: Path, line: str) -> None:
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "sweep.log", "a") as f:
        f.write(line + "\n")


def code_version() -> str:
    """``git`` HEAD of the evtele checkout, ``+dirty`` if evtele/ has local changes."""
    root = Path(__file__).resolve().parents[2]
    git = ["git", "--no-optional-locks", "-C", str(root)]
    try:
        head = subprocess.run(
            [*git, "rev-parse", "--short", "HEAD"], capture_output=True, text=True, timeout=10
        ).stdout.strip()
        dirty = subprocess.run(
            [*git, "status", "--porcelain", "--", "evtele"],
            capture_output=True,
            text=True,
            timeout=10,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return (head or "unknown") + ("+dirty" if dirty else "")


def log_line(stats: RunStats, what: str, code: str | None = None) -> str:
    """One line of sweep.log: when, what, how many episodes ran or were skipped, code version."""
    stamp = time.strftime("%Y-%m-%dT%H:%M:%S")
    return (
        f"{stamp} {what}: total={stats.total} skipped={stats.skipped} ran={stats.ran} "
        f"failed={len(stats.failed)} jobs={stats.jobs} wall_s={stats.wall_s:.1f} "
        f"code={code or code_version()}"
    )


def run_sweep(
    task,
    param: str | None = None,
    values: Sequence[Any] | None = None,
    *,
    axes=None,
    runs: int,
    out_dir: str | Path,
    jobs: int = 0,
    seed0: int = 0,
    progress: bool = True,
    episode_fn=None,
    scheduler: str | None = None,
) -> SweepResult:
    """Run (or complete) a sweep and write results.csv and aggregated.csv.

    Either ``param`` and ``values`` (one axis) or ``axes``, a sequence of
    :class:`Axis` or ``(key, values)`` pairs (values a list or the ``--values``
    text). ``scheduler`` runs the episodes on Dask (see
    :mod:`evtele.experiments.cluster`); ``episode_fn`` replaces the episode
    runner (see :func:`~evtele.experiments.runner.run_episodes`).
    """
    check_runs(runs, seed0, jobs)
    axes = _as_axes(param, values, axes)
    import evtele.sim.episode  # noqa: F401  (now: the code the workers get, see reproduce)

    out = Path(out_dir)
    keys, variants = _grid(task, axes, runs, seed0)
    code = code_version()  # of the code the workers import now, not after the sweep
    names = ",".join(a.column for a in axes)
    stats = run_episodes(
        task,
        keys,
        out,
        jobs=jobs,
        progress=progress,
        desc=f"sweep {names}",
        episode_fn=episode_fn,
        variants=variants,
        scheduler=scheduler,
    )
    what = " ".join(f"{a.column}={','.join(_show(v) for v in a.values)}" for a in axes)
    _append_log(out, log_line(stats, f"sweep {what} runs={runs}", code))
    param_keys = [a.key for a in axes if a.key not in THRESHOLD_KEYS]
    summaries = load_summaries(task, keys, out)
    res_csv = write_csv(
        out / "results.csv",
        [{**{k: s[k] for k in param_keys}, **result_row(s)} for s in summaries],
        [*param_keys, *RESULT_COLUMNS],
    )
    rows = aggregated_rows(summaries, keys, param_keys)
    agg_csv = write_csv(out / "aggregated.csv", rows, aggregated_columns(param_keys))
    cols = [a.column for a in axes]
    points = {}
    for r in rows:
        p = tuple(r[c] for c in cols)
        points[p[0] if len(p) == 1 else p] = r
    return SweepResult(
        stats=stats,
        summaries=summaries,
        aggregated=points,
        results_csv=res_csv,
        aggregated_csv=agg_csv,
        axes=axes,
    )


def _show(v: Any) -> str:
    return repr(v) if isinstance(v, float) else str(v)


def resolve_task(name: str | None, duration_s: float | None = None, robot: str | None = None):
    """A task file path (or one relative to the shipped ``robots/`` folder), or a robot
    name (its shipped ``reach.toml`` if there is one, else :func:`default_task`)."""
    from evtele.robot import SHIPPED_ROBOTS_DIR
    from evtele.sim.task import default_task, load_task

    if name and robot:
        raise ConfigError("give either --task FILE or --robot NAME, not both")
    if not name and not robot:
        raise ConfigError("give --task FILE or --robot NAME")
    if robot:
        shipped = SHIPPED_ROBOTS_DIR / robot / "reach.toml"
        task = load_task(shipped) if shipped.is_file() else default_task(robot)
        return task.with_overrides(duration_s=duration_s)
    p = Path(name)
    if not p.is_file() and (SHIPPED_ROBOTS_DIR / name).is_file():
        p = SHIPPED_ROBOTS_DIR / name
    return load_task(p).with_overrides(duration_s=duration_s)


def _fmt(v: Any, w: int) -> str:
    if isinstance(v, float):
        return f"{v:>{w}g}"
    return f"{str(v):>{w}}"


def print_table(res: SweepResult) -> None:
    """The aggregated table: every point with n_runs, n_failed, means and standard errors."""
    cols = [a.column for a in res.axes]
    ws = [max(len(c), 8) for c in cols]
    head = "  ".join(f"{c:>{w}}" for c, w in zip(cols, ws, strict=True))
    print(
        f"  {head}  {'runs':>4} {'failed':>6}  {'R_est':>7} {'±se':>6} {'P_est':>9} {'±se':>8}"
        f"  {'R_ctrl':>6} {'P_ctrl':>9}  facts"
    )
    for a in res.aggregated.values():
        vals = "  ".join(_fmt(a[c], w) for c, w in zip(cols, ws, strict=True))
        if a["n_runs"] == 0:
            print(f"  {vals}  {0:>4} {a['n_failed']:>6}  (every run failed)")
            continue
        ok = "held" if guarantees_held(a) else "VIOLATED"
        print(
            f"  {vals}  {a['n_runs']:>4} {a['n_failed']:>6}  {a['R_est_mean']:7.4f} "
            f"{a['R_est_se']:6.4f} {a['P_est_mean']:9.4g} {a['P_est_se']:8.2g}  "
            f"{a['R_ctrl_mean']:6.3f} {a['P_ctrl_mean']:9.3g}  {ok}"
        )


def sweep_main(args) -> int:
    """``evtele sweep``: exit 0 if every episode ran and held Facts 1 and 2, else 1."""
    params = list(args.param or [])
    values = list(args.values or [])
    if not params or len(params) != len(values):
        raise ConfigError(
            f"give --param KEY --values V1,V2,... in pairs (got {len(params)} --param, "
            f"{len(values)} --values)"
        )
    axes = [parse_axis(k, v) for k, v in zip(params, values, strict=True)]
    check_runs(args.runs, args.seed0, args.jobs)
    from evtele.transport.config import with_link_flags

    task = with_link_flags(
        args, resolve_task(args.task, args.duration, getattr(args, "robot", None))
    ).with_overrides(policy_encoding=getattr(args, "policy_encoding", None))
    res = run_sweep(
        task,
        axes=axes,
        runs=args.runs,
        out_dir=args.out,
        jobs=args.jobs,
        seed0=args.seed0,
        progress=not getattr(args, "no_progress", False),
        scheduler=getattr(args, "scheduler", None),
    )
    st = res.stats
    names = ", ".join(a.column for a in res.axes)
    print(
        f"sweep {names}: {st.total} episodes ({st.skipped} skipped, {st.ran} run, "
        f"{len(st.failed)} failed) in {st.wall_s:.1f} s on {st.jobs} {st.where}"
    )
    print_table(res)
    print(f"  results in {res.results_csv} and {res.aggregated_csv}")
    for key, err in st.failed:
        print(f"evtele: episode {key.stem} failed: {err.splitlines()[0]}", file=sys.stderr)
    facts = all(guarantees_held(a) for a in res.aggregated.values() if a["n_runs"] > 0)
    missing = any(a["n_failed"] for a in res.aggregated.values())
    return 0 if facts and not st.failed and not missing else 1
