"""``docs/results.md`` states what the benchmarks measured: each table the benchmarks write is
the one they last printed (``docs/results.json``), and every stated block has its record."""

from __future__ import annotations

import json
import math

import pytest

from benchmarks import results
from benchmarks.__main__ import BENCHES, main

RECORDED = json.loads(results.RESULTS_JSON.read_text()) if results.RESULTS_JSON.exists() else {}
PAGE = results.RESULTS_MD.read_text()


def test_every_recorded_table_is_on_the_page_as_measured():
    stated = results.blocks(PAGE)
    for name, record in RECORDED.items():
        assert name in BENCHES, f"docs/results.json: {name} is no benchmark"
        for title, table in record["tables"].items():
            assert stated.get(title) == table, (
                f"docs/results.md: the table '{title}' is not what `{record['command']}` printed"
            )


def test_every_table_on_the_page_has_its_measurement():
    recorded = {t for r in RECORDED.values() for t in r["tables"]}
    assert set(results.blocks(PAGE)) <= recorded, "a bench table without its record in results.json"


def _numbers(value):
    if isinstance(value, dict):
        for v in value.values():
            yield from _numbers(v)
    elif isinstance(value, list):
        for v in value:
            yield from _numbers(v)
    elif isinstance(value, float | int) and not isinstance(value, bool):
        yield value


def test_recorded_figures_are_finite_numbers():
    for record in RECORDED.values():
        assert all(math.isfinite(v) for v in _numbers(record["figures"]))


def test_a_block_is_replaced_in_place_and_a_new_one_appended():
    text = "# R\n\nintro\n\n<!-- bench: A -->\n| old |\n<!-- /bench -->\n\nafter\n"
    out = results.with_tables(text, {"A": "| new |\n|---|", "B": "| b |"})
    assert results.blocks(out) == {"A": "| new |\n|---|", "B": "| b |"}
    assert out.index("intro") < out.index("| new |") < out.index("after") < out.index("| b |")
    assert results.with_tables(out, {"A": "| new |\n|---|", "B": "| b |"}) == out
    # a title with regex characters is matched literally
    odd = results.with_tables(out, {"C (x+y) [mm]": "| c |"})
    assert results.blocks(results.with_tables(odd, {"C (x+y) [mm]": "| d |"}))["C (x+y) [mm]"] == (
        "| d |"
    )


def test_save_writes_the_page_and_the_record_together(tmp_path, monkeypatch):
    md, js = tmp_path / "results.md", tmp_path / "results.json"
    md.write_text("# Results\n")
    monkeypatch.setattr(results, "RESULTS_MD", md)
    monkeypatch.setattr(results, "RESULTS_JSON", js)
    from benchmarks.common import print_table

    results.take_tables()
    print_table("T", [("a", "1", "", ">= 1")])
    results.save("robot", {"run": {"x": 1.5, "bad": float("nan")}}, results.take_tables())
    record = json.loads(js.read_text())["robot"]
    assert record["figures"] == {"run": {"x": 1.5, "bad": None}}
    assert results.blocks(md.read_text()) == record["tables"]
    assert "| a " in record["tables"]["T"]


def test_an_unknown_benchmark_is_refused(capsys):
    assert main(["no-such-bench"]) == 2
    assert "unknown no-such-bench" in capsys.readouterr().out


@pytest.mark.parametrize("name", sorted(BENCHES))
def test_every_benchmark_module_has_its_functions(name):
    import importlib

    module = importlib.import_module(f"benchmarks.bench_{name}")
    assert all(callable(getattr(module, fn, None)) for fn in BENCHES[name])
