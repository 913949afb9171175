"""The security of one run: both sides' SecOC endpoints and their freshness state.

A simulation runs the robot and the operator in one process, so one
:class:`LinkSecurity` holds both sides' :class:`~evtele.security.secoc.SecOCEndpoint`;
a live node (``evtele robot``, ``evtele operator``) holds only its own side
(``sides=("robot",)``), and a setup that only plans with the authenticated message
sizes holds none (``sides=()``). Each side's freshness lives in
``<state_dir>/robot.json`` or ``<state_dir>/operator.json`` (default
``state_dir``: ``<key file>.state/`` next to the key, mode 0700), locked while a
side is open, so that a later run with the same key rejects what an earlier one
sent and two processes can never share one side's counters.
"""

from __future__ import annotations

import os
from pathlib import Path

from evtele.errors import ConfigError
from evtele.security.keys import derive_keys, load_key_file
from evtele.security.secoc import SIDES, TRAILER_BYTES, FreshnessStore, SecOCEndpoint

__all__ = ["LinkSecurity", "default_state_dir"]


def default_state_dir(key_file: str | Path) -> Path:
    """``<key file>.state``: where a run keeps its freshness state by default."""
    return Path(str(Path(key_file).expanduser()) + ".state")


class LinkSecurity:
    """The sides of an authenticated link that this process holds (both in a
    simulation, one in a live node). ``repr`` names the key file, never the key."""

    overhead_bytes = TRAILER_BYTES

    def __init__(
        self,
        robot: SecOCEndpoint | None,
        operator: SecOCEndpoint | None,
        source: str = "",
    ) -> None:
        self._sides = {
            name: ep for name, ep in (("robot", robot), ("operator", operator)) if ep is not None
        }
        self.source = source

    @classmethod
    def from_key_file(
        cls,
        key_file: str | Path,
        *,
        state_dir: str | Path | None = None,
        sides: tuple[str, ...] = SIDES,
    ) -> LinkSecurity:
        """The ``sides`` of the link keyed by ``key_file`` (each opens and locks its
        freshness file in ``state_dir``; ``sides=()`` opens none)."""
        bad = [s for s in sides if s not in SIDES]
        if bad:
            raise ConfigError(f"sides={bad!r}: use 'robot' and/or 'operator'")
        keys = derive_keys(load_key_file(key_file))
        if not sides:
            return cls(None, None, str(key_file))
        d = Path(state_dir) if state_dir is not None else default_state_dir(key_file)
        try:
            d.mkdir(mode=0o700, parents=True, exist_ok=True)
        except OSError as err:
            raise ConfigError(
                f"freshness state folder {str(d)!r} cannot be created ({err.strerror})"
            ) from err
        stores: dict[str, FreshnessStore] = {}
        try:
            for side in SIDES:
                if side in sides:
                    stores[side] = FreshnessStore(d / f"{side}.json")
        except Exception:
            for s in stores.values():
                s.close()
            raise
        os.chmod(d, 0o700)
        eps = {side: SecOCEndpoint(side, keys, st) for side, st in stores.items()}
        return cls(eps.get("robot"), eps.get("operator"), str(key_file))

    @property
    def sides(self) -> tuple[str, ...]:
        """The sides this process holds."""
        return tuple(self._sides)

    def side(self, side: str) -> SecOCEndpoint:
        ep = self._sides.get(side)
        if ep is None:
            held = " and ".join(self._sides) or "no side"
            raise ConfigError(
                f"this process holds {held} of the link's security, not the {side} side"
            )
        return ep

    def close(self) -> None:
        for ep in self._sides.values():
            ep.store.close()

    def __repr__(self) -> str:
        return f"LinkSecurity(source={self.source!r})"

    __str__ = __repr__

    def __reduce__(self):
        raise TypeError("a LinkSecurity holds keys and is not picklable; pass the key file")
