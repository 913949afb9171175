"""The security of one run: both sides' SecOC endpoints and their freshness state.

A simulation runs the robot and the operator in one process, so one
:class:`LinkSecurity` holds both sides' :class:`~evtele.security.secoc.SecOCEndpoint`
(a real robot process would hold only its own). Their freshness lives in
``<state_dir>/robot.json`` and ``<state_dir>/operator.json`` (default
``state_dir``: ``<key file>.state/`` next to the key, mode 0700), so that a
later run with the same key rejects what an earlier one sent.
"""

from __future__ import annotations

import os
from pathlib import Path

from evtele.errors import ConfigError
from evtele.security.keys import derive_keys, load_key_file
from evtele.security.secoc import TRAILER_BYTES, FreshnessStore, SecOCEndpoint

__all__ = ["LinkSecurity", "default_state_dir"]


def default_state_dir(key_file: str | Path) -> Path:
    """``<key file>.state``: where a run keeps its freshness state by default."""
    return Path(str(Path(key_file).expanduser()) + ".state")


class LinkSecurity:
    """Both sides of an authenticated link. ``repr`` names the key file, never the key."""

    overhead_bytes = TRAILER_BYTES

    def __init__(self, robot: SecOCEndpoint, operator: SecOCEndpoint, source: str = "") -> None:
        self._sides = {"robot": robot, "operator": operator}
        self.source = source

    @classmethod
    def from_key_file(
        cls, key_file: str | Path, *, state_dir: str | Path | None = None
    ) -> LinkSecurity:
        keys = derive_keys(load_key_file(key_file))
        d = Path(state_dir) if state_dir is not None else default_state_dir(key_file)
        try:
            d.mkdir(mode=0o700, parents=True, exist_ok=True)
        except OSError as err:
            raise ConfigError(
                f"freshness state folder {str(d)!r} cannot be created ({err.strerror})"
            ) from err
        stores = []
        try:
            for side in ("robot", "operator"):
                stores.append(FreshnessStore(d / f"{side}.json"))
        except Exception:
            for s in stores:
                s.close()
            raise
        os.chmod(d, 0o700)
        return cls(
            SecOCEndpoint("robot", keys, stores[0]),
            SecOCEndpoint("operator", keys, stores[1]),
            str(key_file),
        )

    def side(self, side: str) -> SecOCEndpoint:
        return self._sides[side]

    def close(self) -> None:
        for ep in self._sides.values():
            ep.store.close()

    def __repr__(self) -> str:
        return f"LinkSecurity(source={self.source!r})"

    __str__ = __repr__

    def __reduce__(self):
        raise TypeError("a LinkSecurity holds keys and is not picklable; pass the key file")
