"""The docs as data: the README stays a short reference, every results block is what
bench/render_results.py makes of the committed docs/results/*.json (no figure typed by hand),
the CLI table names every command, the links resolve, and the README's library example runs."""

from __future__ import annotations

import argparse
import ast
import inspect
import re
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
import render_results as R  # noqa: E402  (bench/render_results.py)

README = ROOT / "README.md"
EXAMPLE = re.compile(r"<!-- example:library -->\n```python\n(?P<code>.*?)```\n<!-- /example -->", re.S)


def _docs() -> list[Path]:
    return [README, *sorted((ROOT / "docs").glob("*.md"))]


def test_readme_is_at_most_150_lines():
    assert len(README.read_text().splitlines()) <= 150


@pytest.mark.parametrize("path", _docs(), ids=lambda p: p.name)
def test_every_results_block_is_rendered_from_the_committed_json(path: Path):
    text = path.read_text()
    assert text.count("<!-- results:") == text.count("<!-- /results -->"), "unbalanced results markers"
    for name, body in R.blocks(text):
        assert name in R.RENDERERS, f"{path.name}: unknown results block {name!r}"
        assert body == R.render(name), (f"{path.name}: block {name!r} differs from docs/results/*.json: "
                                        f"run python bench/render_results.py")
    assert R.update(text) == text


def test_readme_holds_the_headline_blocks():
    names = [n for n, _ in R.blocks(README.read_text())]
    assert {"demo_cost", "demo_table", "targets"} <= set(names)


def test_renderer_stamps_each_table_with_its_commit_and_flags_a_missing_json(tmp_path: Path, monkeypatch):
    body = R.render("demo_table")
    demo = R.load("demo")
    assert demo is not None and f"commit `{demo['commit'][:7]}`" in body
    monkeypatch.setattr(R, "RESULTS", tmp_path)  # no JSON at all
    assert "Not measured yet" in R.render("demo_table") and "bench/demo_results.py" in R.render("demo_cost")
    with pytest.raises(SystemExit):
        R.render("no_such_block")


def test_renderer_check_mode_finds_a_stale_block(tmp_path: Path):
    doc = tmp_path / "page.md"
    doc.write_text("x\n<!-- results:fault_inputs -->\n| typed | by hand |\n<!-- /results -->\n")
    assert R.main(["--check", str(doc)]) == 1 and "typed" in doc.read_text()
    assert R.main([str(doc)]) == 0 and R.main(["--check", str(doc)]) == 0


def test_cli_table_names_every_command():
    from da4ad.cli import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    text = README.read_text()
    missing = [name for name in sub.choices if f"`da4ad {name}" not in text]
    assert not missing, f"README's CLI table lacks: {missing}"


@pytest.mark.parametrize("path", _docs(), ids=lambda p: p.name)
def test_relative_links_resolve(path: Path):
    for target in re.findall(r"\]\(([^)#\s]+)\)", path.read_text()):
        if "://" not in target:
            assert (path.parent / target).exists(), f"{path.name}: link to {target} is broken"


def _example() -> str:
    m = EXAMPLE.search(README.read_text())
    assert m, "README: no library example between <!-- example:library --> markers"
    return m["code"]


def test_library_example_imports_and_calls_match_the_api():
    """Every import of the example resolves, and every method it calls exists with the
    arguments it passes (checked against the signatures, without data)."""
    tree = ast.parse(_example())
    names: dict[str, object] = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            mod = __import__(node.module, fromlist=[a.name for a in node.names])
            for a in node.names:
                names[a.asname or a.name] = getattr(mod, a.name)
    from da4ad.io.reader import LogReader
    from da4ad.pipeline import Pipeline

    assert names["Pipeline"] is Pipeline and names["LogReader"] is LogReader
    inspect.signature(Pipeline.from_config).bind(None, map_path="m.db")
    for method, args in (("on_state", (print,)), ("on_measurement", (print,)), ("feed_imu", (None,)),
                         ("feed_frames", ([],)), ("feed_gnss", (None,)), ("close", ())):
        inspect.signature(getattr(Pipeline, method)).bind(None, *args)
    inspect.signature(LogReader).bind("x.mcap")
    inspect.signature(LogReader.messages).bind(None, ["/imu/data"])
    called = {n.func.attr for n in ast.walk(tree) if isinstance(n, ast.Call) and isinstance(n.func, ast.Attribute)}
    assert {"from_config", "on_state", "on_measurement", "feed_imu", "feed_frames", "feed_gnss",
            "close", "messages"} <= called


@pytest.mark.slow
def test_library_example_runs_on_a_tiny_world(tmp_path: Path, monkeypatch, capsys):
    """The example itself, unchanged, on a 6 s clip laid out as the demo lays out its outputs."""
    from da4ad.sim.config import load_sim_config
    from da4ad.sim.drive import main as simulate
    from da4ad.visual_meas.config import load_mapping_config
    from da4ad.visual_meas.mapping import main as build_map

    demo = tmp_path / "demo_out"
    cfg = load_sim_config(None, {"route": {"length_m": 300.0}, "drive": {"start_still_s": 1.0}})
    simulate(cfg, demo / "logs", trials=[0, 1], duration_s=6.0, progress=False)
    build_map(load_mapping_config(), sorted((demo / "logs").glob("00_*.mcap"))[0], demo / "map.db", progress=False)
    online = sorted((demo / "logs").glob("01_*.mcap"))[0]
    code = _example().replace("demo_out/logs/01_afternoon.mcap", f"demo_out/logs/{online.name}")
    monkeypatch.chdir(tmp_path)
    exec(compile(code, "README.md library example", "exec"), {})
    out = capsys.readouterr().out
    epochs = int(re.search(r"(\d+) fused epochs", out)[1])
    assert epochs > 0
