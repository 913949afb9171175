"""report.md of a reproduction: measured numbers against what the paper reports.

Each row of the table is one statement of the paper's Sec. IV, the measured
number, and PASS or DIFFERS by a criterion stated in the row. The criteria for
the two numbers the paper gives (R_est = 0.19, P_est = 0.65 at delta_est = 2)
allow 25 % or three standard errors, whichever is larger: the paper states
them to two digits and leaves choices unstated that move them (the
measurement noise and the KL argument order most; see the sensitivity study
in docs/REPRODUCTION.md and the report's notes).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

__all__ = ["Check", "PAPER_TOLERANCE", "paper_checks", "render_report"]

#: Relative tolerance for the paper's two stated numbers (see module docstring).
PAPER_TOLERANCE = 0.25


#: Kinds of check: ``"bound"`` -- Fact 1 or 2, guaranteed by construction, so a failure
#: is a fault of the code (``evtele reproduce`` exits 1); ``"paper"`` -- a number or a
#: claim of the paper's Sec. IV that a faithful reproduction should meet.
CHECK_KINDS = ("bound", "paper")


@dataclass(frozen=True)
class Check:
    """One row of the report's table."""

    statement: str  # what the paper says (with its figure / section)
    paper: str  # the paper's number or claim
    measured: str  # what we measured
    ok: bool
    criterion: str
    kind: str = "paper"  # one of CHECK_KINDS; decides what fails the run, not the wording

    def __post_init__(self) -> None:
        if self.kind not in CHECK_KINDS:
            raise ValueError(f"check kind {self.kind!r} is not one of {CHECK_KINDS}")

    @property
    def verdict(self) -> str:
        return "PASS" if self.ok else "DIFFERS"


def _close(measured: float, se: float, paper: float) -> bool:
    tol = max(PAPER_TOLERANCE * abs(paper), 3.0 * (se if math.isfinite(se) else 0.0))
    return abs(measured - paper) <= tol


def _pm(m: float, se: float, fmt: str = ".3f") -> str:
    return f"{m:{fmt}} ± {se:{fmt}}" if math.isfinite(se) else f"{m:{fmt}}"


def _row(rows: Sequence[Mapping[str, Any]], col: str, value: float) -> Mapping[str, Any] | None:
    for r in rows:
        if float(r[col]) == float(value):
            return r
    return None


def paper_checks(
    fig7: Sequence[Mapping[str, Any]],
    fig8: Sequence[Mapping[str, Any]],
    fig6_windows: Mapping[str, Mapping[str, float]],
    *,
    window_labels: Sequence[str],
    rates_per_s: Mapping[str, float],
) -> list[Check]:
    """The table: ``fig7``/``fig8`` are the rows of fig7.csv / fig8.csv, ``fig6_windows``
    maps ``"est"``/``"ctrl"`` to the mean trigger rate in the windows
    ``window_labels`` = (before, during, after the high-noise window)."""
    checks: list[Check] = []

    def add(
        statement: str, paper: str, measured: str, ok: bool, criterion: str, kind: str = "paper"
    ) -> None:
        checks.append(Check(statement, paper, measured, bool(ok), criterion, kind))

    near = "within 25 % or 3 s.e."
    r2 = _row(fig7, "delta_est", 2.0)
    if r2 is not None:
        R, Rse, P, Pse = r2["R_est_mean"], r2["R_est_se"], r2["P_est_mean"], r2["P_est_se"]
        add(
            "Fig. 7, Sec. IV-D: R_est at δ_est = 2", "0.19", _pm(R, Rse), _close(R, Rse, 0.19), near
        )
        add(
            "Fig. 7, Sec. IV-D: P_est at δ_est = 2", "0.65", _pm(P, Pse), _close(P, Pse, 0.65), near
        )
    r0 = _row(fig7, "delta_est", 0.0)
    if r0 is not None:
        R, P = r0["R_est_mean"], r0["P_est_mean"]
        add(
            "Sec. IV-D: δ_est = 0 is full communication and optimal estimation",
            "R_est = 1, P_est = 0",
            f"R_est = {R:.4g}, P_est = {P:.3g}",
            R == 1.0 and P == 0.0,
            "exactly",
        )
    # The same three checks for each link: the bound on P (per point), the bound
    # on d (per step or decision), and communication falling with the threshold.
    for rows, x, fact, fig, eq, unit, what in (
        (fig7, "est", 1, 7, 14, "step", "communication"),
        (fig8, "ctrl", 2, 8, 18, "decision", "policy communication"),
    ):
        P, d, R, delta = f"P_{x}", f"d_{x}", f"R_{x}", f"δ_{x}"
        add(
            f"Fact {fact}, Fig. {fig}: {P} ≤ {delta} at every {delta}",
            f"{P} ≤ {delta}",
            f"largest {P}/{delta} = " + _ratio(rows, f"{P}_mean", f"delta_{x}"),
            all(r[f"{P}_mean"] <= r[f"delta_{x}"] for r in rows),
            "every point",
            "bound",
        )
        add(
            f"Fact {fact} ({eq}): {d} ≤ {delta} at every {unit} of every run",
            "guaranteed",
            f"largest {d}/{delta} = " + _ratio(rows, f"max_{d}", f"delta_{x}"),
            all(r[f"max_{d}"] <= r[f"delta_{x}"] for r in rows),
            f"every {unit}",
            "bound",
        )
        Rs = [r[f"{R}_mean"] for r in sorted(rows, key=lambda r: r[f"delta_{x}"])]
        add(
            f"Fig. {fig}: {what} falls as {delta} grows",
            f"{R} decreasing",
            f"{R} = " + ", ".join(f"{v:.3f}" for v in Rs),
            _non_increasing(Rs),
            f"non-increasing in {delta}",
        )
    b, d, a = window_labels
    e, c = fig6_windows["est"], fig6_windows["ctrl"]
    add(
        f"Fig. 6: few estimates in {b}, more in {d} (high noise)",
        "rate up in the noisy window",
        f"γ_est per step: {e['before']:.3f} ({b}), {e['during']:.3f} ({d}), {e['after']:.3f} ({a})",
        e["during"] > 2.0 * e["before"],
        "during > 2 × before",
    )
    add(
        f"Fig. 6: more policy updates in {d} (high noise)",
        "rate up in the noisy window",
        f"γ_ctrl per decision: {c['before']:.3f} ({b}, after the first), "
        f"{c['during']:.3f} ({d}), {c['after']:.3f} ({a})",
        c["during"] > c["before"],
        "during > before",
    )
    late = f"{c['late_from_s']:g} s on"
    add(
        "Fig. 6: control decisions are taken toward the end of the horizon",
        "γ_ctrl ramps up late",
        f"γ_ctrl per decision: {c['late']:.3f} (last quarter, {late}) vs "
        f"{c['earlier']:.3f} (earlier decisions, after the first)",
        c["late"] > c["earlier"],
        "last quarter > earlier",
    )
    add(
        "Sec. V: policies are sent far less often than estimates",
        "asymmetric",
        f"{rates_per_s['est']:.2f} estimates/s vs {rates_per_s['ctrl']:.2f} policies/s",
        rates_per_s["ctrl"] < rates_per_s["est"],
        "policies/s < estimates/s",
    )
    return checks


def _non_increasing(v: Sequence[float]) -> bool:
    return all(b <= a for a, b in zip(v, v[1:], strict=False))


def _ratio(rows, num: str, den: str) -> str:
    """Largest ``num/den`` over the rows with ``den`` > 0 (and at which ``den``)."""
    pos = [r for r in rows if r[den] > 0]
    s = "n/a"
    if pos:
        w = max(pos, key=lambda r: r[num] / r[den])
        s = f"{w[num] / w[den]:.6g} (at δ = {w[den]:g})"
    zero = [r[num] for r in rows if r[den] == 0]
    if zero:
        s += f"; at δ = 0: {max(zero):.3g}"
    return s


def render_report(
    checks: Sequence[Check],
    *,
    header: Sequence[str],
    fig7: Sequence[Mapping[str, Any]],
    fig8: Sequence[Mapping[str, Any]],
    notes: Sequence[str] = (),
) -> str:
    """The Markdown text of report.md."""
    out = ["# Reproduction of Sec. IV", ""]
    out += list(header) + [""]
    n_pass = sum(c.ok for c in checks)
    out += [f"## Against the paper ({n_pass} of {len(checks)} PASS)", ""]
    out += [
        "| paper's statement | paper | measured | criterion | verdict |",
        "|---|---|---|---|---|",
    ]
    for c in checks:
        out.append(
            f"| {c.statement} | {c.paper} | {c.measured} | {c.criterion} | **{c.verdict}** |"
        )
    out += ["", "## Fig. 7 points (δ_ctrl fixed)", ""]
    out += _points(fig7, "est")
    out += ["", "## Fig. 8 points (δ_est fixed)", ""]
    out += _points(fig8, "ctrl")
    if notes:
        out += ["", "## Notes", ""] + [f"- {n}" for n in notes]
    return "\n".join(out) + "\n"


def _points(rows: Sequence[Mapping[str, Any]], w: str) -> list[str]:
    out = [
        f"| δ_{w} | R_{w} | P_{w} | max d_{w} | bytes {w} | final error |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        cells = [
            f"{r[f'delta_{w}']:g}",
            _pm(r[f"R_{w}_mean"], r[f"R_{w}_se"]),
            _pm(r[f"P_{w}_mean"], r[f"P_{w}_se"], ".4g"),
            f"{r[f'max_d_{w}']:.6g}",
            f"{r[f'bytes_{w}_mean']:.0f}",
            _pm(r["final_error_mean"], r["final_error_se"], ".3g"),
        ]
        out.append("| " + " | ".join(cells) + " |")
    return out
