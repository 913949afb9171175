"""tools/mutation_report.py: the survivors' share of all mutants, and its check that
docs/MUTATION.md names every survivor (one name, or a run ``..._mutmut_3..5``)."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def report_tool():
    spec = importlib.util.spec_from_file_location(
        "mutation_report", ROOT / "tools" / "mutation_report.py"
    )
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


def test_names_and_runs_of_names_are_justified_and_nothing_else(report_tool):
    doc = (
        "- `evtele.wire.x_pack__mutmut_3..5`, `evtele.nodes.a.xǁCǁf__mutmut_12`: equivalent.\n"
        "  Not code: evtele.wire.x_pack__mutmut_9, `evtele.wire.x_pack__mutmut_` alone.\n"
    )
    assert report_tool.justified(doc) == {
        "evtele.wire.x_pack__mutmut_3",
        "evtele.wire.x_pack__mutmut_4",
        "evtele.wire.x_pack__mutmut_5",
        "evtele.nodes.a.xǁCǁf__mutmut_12",
    }


def test_the_report_exits_1_while_a_survivor_is_unnamed(report_tool, tmp_path, monkeypatch, capsys):
    mutants = tmp_path / "mutants"
    (mutants / "evtele").mkdir(parents=True)
    codes = {"evtele.wire.x_pack__mutmut_1": 1, "evtele.wire.x_pack__mutmut_2": 0}
    (mutants / "evtele" / "wire.py.meta").write_text(json.dumps({"exit_code_by_key": codes}))
    doc = tmp_path / "MUTATION.md"
    monkeypatch.setattr(report_tool, "MUTANTS", mutants)
    monkeypatch.setattr(report_tool, "ROOT", tmp_path)
    monkeypatch.setattr(report_tool, "DOC", doc)
    doc.write_text("nothing named\n")
    assert report_tool.report(None) == 1
    out = capsys.readouterr().out
    assert "1 of 2 mutants, 50.0 %" in out
    assert "not justified: survived  evtele.wire.x_pack__mutmut_2" in out
    doc.write_text("- `evtele.wire.x_pack__mutmut_2`: equivalent\n")
    assert report_tool.report(None) == 0
    assert "justified in MUTATION.md: 1 of 1" in capsys.readouterr().out
