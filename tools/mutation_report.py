"""Run mutmut (``--run``) and report, per module, how many mutants it killed and which survived.

``make mutation`` calls ``python tools/mutation_report.py --run --jobs N`` (4 per core). Without
``--run`` it only reports on the results in ``mutants/`` (mutmut's own folder).
Configuration: ``[tool.mutmut]`` in pyproject.toml; the survivors are discussed in
docs/MUTATION.md. A survivor is a mutant that the test selection did not notice; a
mutant in code that no selected test runs is counted apart ("no tests"), and counts
as surviving in the percentage, which is taken of all mutants (and of those checked,
if the run was interrupted).

Every survivor must be justified in docs/MUTATION.md: the report lists the survivors
whose full mutmut name is not written there (in backticks, one name or a contiguous
run ``evtele.wire.x_pack__mutmut_12..17``) and exits 1 if there are any.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import resource
import subprocess
import sys
import time
from collections import Counter, defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
MUTANTS = ROOT / "mutants"
DOC = ROOT / "docs" / "MUTATION.md"
# a survivor's name in the doc: `evtele.mod.x_func__mutmut_12` or a run `...__mutmut_12..17`
_NAMED = re.compile(r"`(evtele\.[^`\s]+?__mutmut_)(\d+)(?:\.\.(\d+))?`")
# mutmut's exit codes (mutmut/stats.py)
STATUS = {
    1: "killed",
    3: "killed",
    0: "survived",
    5: "no tests",
    33: "no tests",
    34: "skipped",
    36: "timeout",
    37: "killed",
    24: "timeout",
    -24: "timeout",
    152: "timeout",
    255: "timeout",
    -9: "segfault",
    -11: "segfault",
    None: "not checked",
}


def collect() -> tuple[dict[str, Counter[str]], list[str]]:
    by_module: dict[str, Counter[str]] = defaultdict(Counter)
    survivors: list[str] = []
    for meta in sorted(MUTANTS.glob("evtele/**/*.py.meta")):
        module = str(meta.relative_to(MUTANTS))[: -len(".meta")]
        codes = json.loads(meta.read_text())["exit_code_by_key"]
        for name, code in codes.items():
            status = STATUS.get(code, "suspicious")
            by_module[module][status] += 1
            if status in ("survived", "no tests", "suspicious"):
                survivors.append(f"{status:9s} {name}")
    return by_module, survivors


def justified(doc: str) -> set[str]:
    """The mutant names that ``doc`` justifies (each written out, or as a run a..b)."""
    names: set[str] = set()
    for stem, first, last in _NAMED.findall(doc):
        lo, hi = int(first), int(last or first)
        names.update(f"{stem}{i}" for i in range(lo, hi + 1))
    return names


def report(elapsed_s: float | None, cpu_s: float | None = None) -> int:
    by_module, survivors = collect()
    if not by_module:
        print("no mutmut results in mutants/ (run `make mutation`)")
        return 1
    cols = ["killed", "timeout", "survived", "no tests", "suspicious", "skipped", "not checked"]
    print(f"{'module':32s} {'total':>6s} " + " ".join(f"{c:>11s}" for c in cols))
    total: Counter[str] = Counter()
    for module, c in sorted(by_module.items()):
        n = sum(c.values())
        if n == 0:
            continue
        total.update(c)
        print(f"{module:32s} {n:6d} " + " ".join(f"{c[k]:11d}" for k in cols))
    n = sum(total.values())
    print(f"{'all':32s} {n:6d} " + " ".join(f"{total[k]:11d}" for k in cols))
    alive = total["survived"] + total["no tests"] + total["suspicious"]
    checked = n - total["not checked"] - total["skipped"]
    print(
        f"\nsurvivors (survived, no tests, suspicious): {alive} of {n} mutants, "
        f"{100 * alive / max(n, 1):.1f} %"
    )
    if total["not checked"]:
        print(
            f"not checked (run interrupted): {total['not checked']}; of the {checked} checked, "
            f"{100 * alive / max(checked, 1):.1f} % survived"
        )
    if elapsed_s is not None:
        print(f"runtime: {elapsed_s / 60:.1f} min")
    if cpu_s is not None:  # the machine may be shared: the CPU time says what the run cost
        print(f"CPU time (user + system, mutmut and its workers): {cpu_s / 60:.1f} min")
    out = MUTANTS / "survivors.txt"
    out.write_text("\n".join(survivors) + "\n")
    print(f"each survivor: {out}; `mutmut show NAME` prints its diff")
    named = justified(DOC.read_text(encoding="utf-8")) if DOC.exists() else set()
    missing = [line for line in survivors if line.split()[-1] not in named]
    ok = len(survivors) - len(missing)
    print(f"justified in {DOC.relative_to(ROOT)}: {ok} of {len(survivors)}")
    for line in missing:
        print(f"  not justified: {line}")
    return 1 if missing else 0


def main() -> int:
    global MUTANTS
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", action="store_true", help="run mutmut first (default: off)")
    ap.add_argument(
        "--jobs",
        type=int,
        default=4 * (os.cpu_count() or 1),
        help="mutmut workers (default: 4 per core)",
    )
    ap.add_argument(
        "--mutants",
        type=Path,
        default=MUTANTS,
        help="mutmut's folder to report on (default: mutants/)",
    )
    args = ap.parse_args()
    MUTANTS = args.mutants
    elapsed = cpu = None
    if args.run:
        t0 = time.monotonic()
        mutmut = Path(sys.executable).parent / "mutmut"
        cmd = [str(mutmut), "run", "--max-children", str(args.jobs)]
        MUTANTS.mkdir(exist_ok=True)
        with open(MUTANTS / "run.log", "w") as log:  # mutmut's progress display
            r = subprocess.run(cmd, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)
        elapsed = time.monotonic() - t0
        usage = resource.getrusage(resource.RUSAGE_CHILDREN)  # waited-for descendants
        cpu = usage.ru_utime + usage.ru_stime
        if r.returncode != 0:
            print(f"mutmut run exited {r.returncode}", file=sys.stderr)
    return report(elapsed, cpu)


if __name__ == "__main__":
    sys.exit(main())
