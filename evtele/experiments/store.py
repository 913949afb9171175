"""One small JSON file per finished episode: what makes a sweep resumable.

An episode of a sweep is identified by its :class:`EpisodeKey` -- the two
thresholds, the seed and any other task keys the sweep varies (``params``,
dotted task-file keys such as ``noise.measurement_std``) -- on top of a fixed
task. Its record
(``DIR/episodes/<key>.json``) holds the episode's ``summary`` plus the trigger
instants that Fig. 6 needs (the steps where gamma_est = 1, the decision steps
and gamma_ctrl at each), and is written atomically, so a file that exists is
complete: a sweep that is killed half-way leaves only whole records behind,
and a rerun skips exactly those.

The base task (without the two thresholds) is fingerprinted; a record of
another task configuration in the same folder is refused rather than mixed in.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Iterable, Mapping
from dataclasses import MISSING, asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from evtele.errors import ConfigError

__all__ = [
    "RECORD_FORMAT",
    "EpisodeKey",
    "EpisodeStore",
    "task_fingerprint",
    "make_record",
    "summary_of",
]

RECORD_FORMAT = 1

# Fields that do not change what an episode computes (or that the key carries).
_NOT_FINGERPRINTED = ("delta_est", "delta_ctrl", "source", "description")
_REQUIRED = object()


def _frozen(v: Any) -> Any:
    """A task-file value in hashable form (TOML arrays -> tuples)."""
    if isinstance(v, list | tuple):
        return tuple(_frozen(x) for x in v)
    if isinstance(v, dict):
        return tuple(sorted((str(k), _frozen(x)) for k, x in v.items()))
    return v


def _order(v: Any) -> tuple:
    """Sort key of a value: numbers in numeric order, then strings, then the rest."""
    if isinstance(v, bool):
        return (1, str(v))
    if isinstance(v, int | float):
        return (0, float(v))
    if isinstance(v, str):
        return (1, v)
    return (2, json.dumps(v, default=str))


@dataclass(frozen=True)
class EpisodeKey:
    """One episode of a sweep: thresholds (12), (16), the seed of its generator and
    the other task keys the sweep sets (``params``: sorted ``(dotted key, value)`` pairs).
    """

    delta_est: float
    delta_ctrl: float
    seed: int
    params: tuple[tuple[str, Any], ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "delta_est", float(self.delta_est))
        object.__setattr__(self, "delta_ctrl", float(self.delta_ctrl))
        object.__setattr__(self, "seed", int(self.seed))
        items = self.params.items() if isinstance(self.params, Mapping) else self.params
        object.__setattr__(self, "params", tuple(sorted((str(k), _frozen(v)) for k, v in items)))

    def sort_key(self) -> tuple:
        """Grid order: params, then thresholds, then seed."""
        return (
            tuple((k, _order(v)) for k, v in self.params),
            self.delta_est,
            self.delta_ctrl,
            self.seed,
        )

    def __lt__(self, other: EpisodeKey) -> bool:
        return self.sort_key() < other.sort_key()

    @property
    def stem(self) -> str:
        """File name without suffix; ``repr`` of a float round-trips exactly.

        Keys with ``params`` add a hash of them (the record holds them in full).
        """
        base = f"de{self.delta_est!r}_dc{self.delta_ctrl!r}_s{self.seed:05d}"
        if not self.params:
            return base
        text = json.dumps([list(p) for p in self.params], sort_keys=True, default=str)
        return f"{base}_p{hashlib.sha256(text.encode()).hexdigest()[:12]}"

    def as_dict(self) -> dict[str, Any]:
        """JSON form; ``params`` only when there are some (older records have none)."""
        d: dict[str, Any] = {
            "delta_est": self.delta_est,
            "delta_ctrl": self.delta_ctrl,
            "seed": self.seed,
        }
        if self.params:
            d["params"] = {k: _plain(v) for k, v in self.params}
        return d


def task_fingerprint(task) -> str:
    """A short hash of everything in ``task`` except the thresholds and its file path.

    Fields at their default value are left out, so that adding a field with a
    default to :class:`~evtele.sim.task.Task` keeps the stored sweeps valid.
    """
    values = asdict(task)
    d = {}
    for f in fields(task):
        if f.name in _NOT_FINGERPRINTED:
            continue
        if f.default is not MISSING:
            default = f.default
        elif f.default_factory is not MISSING:
            default = f.default_factory()
        else:
            default = _REQUIRED
        if default is _REQUIRED or values[f.name] != default:
            d[f.name] = values[f.name]
    text = json.dumps(d, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _plain(o: Any) -> Any:
    if isinstance(o, dict):
        return {str(k): _plain(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [_plain(v) for v in o]
    if isinstance(o, np.integer | np.bool_):
        return o.item()
    if isinstance(o, np.floating | float):
        f = float(o)
        return f if math.isfinite(f) else repr(f)  # JSON has no inf / nan
    if isinstance(o, np.ndarray):
        return _plain(o.tolist())
    if o is None or isinstance(o, bool | int | str):
        return o
    return str(o)


def make_record(key: EpisodeKey, fingerprint: str, arrays: dict, summary: dict) -> dict:
    """The stored form of one episode (JSON-ready)."""
    return {
        "format": RECORD_FORMAT,
        "key": key.as_dict(),
        "task_fingerprint": fingerprint,
        "n_steps": int(len(arrays["gamma_est"])),
        "ts_s": float(arrays["ts_s"]),
        "est_steps": np.flatnonzero(arrays["gamma_est"]).tolist(),
        "ctrl_steps": np.asarray(arrays["ctrl_steps"]).tolist(),
        "gamma_ctrl": np.asarray(arrays["gamma_ctrl"]).astype(int).tolist(),
        "summary": _plain(summary),
    }


class EpisodeStore:
    """The folder ``DIR/episodes/`` of one task configuration."""

    def __init__(self, out_dir: str | Path, fingerprint: str) -> None:
        self.root = Path(out_dir) / "episodes"
        self.fingerprint = fingerprint

    def path(self, key: EpisodeKey) -> Path:
        return self.root / f"{key.stem}.json"

    def full_dir(self, key: EpisodeKey) -> Path:
        """Where a complete episode log (episode.npz, summary.json) is kept, if asked for."""
        return self.root / f"{key.stem}.full"

    def is_done(self, key: EpisodeKey, *, full: bool = False) -> bool:
        if not self.path(key).is_file():
            return False
        return not full or (self.full_dir(key) / "episode.npz").is_file()

    def load(self, key: EpisodeKey) -> dict:
        p = self.path(key)
        try:
            rec = json.loads(p.read_text())
        except (OSError, json.JSONDecodeError) as err:
            raise ConfigError(
                f"episode record {p} is unreadable ({err}); delete it and rerun"
            ) from err
        if rec.get("task_fingerprint") != self.fingerprint:
            raise ConfigError(
                f"{p} was made with another task configuration (fingerprint "
                f"{rec.get('task_fingerprint')} != {self.fingerprint}); use a new --out"
            )
        return rec

    def check_compatible(self, keys: Iterable[EpisodeKey]) -> None:
        """Refuse a folder whose existing records belong to another task configuration."""
        for key in keys:
            if self.path(key).is_file():
                self.load(key)
                return

    def save(self, record: dict) -> Path:
        from evtele.sim.episode import atomic_write_bytes

        key = EpisodeKey(**record["key"])
        text = json.dumps(record, separators=(",", ":"), allow_nan=False)
        p = self.path(key)
        atomic_write_bytes(p, text.encode())
        return p


def summary_of(record: dict) -> dict:
    """The episode summary with inf/nan restored from their string form."""
    s = dict(record["summary"])
    for k, v in s.items():
        if v in ("inf", "-inf", "nan"):
            s[k] = float(v)
    return s
