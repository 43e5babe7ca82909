"""The CLI as a user meets it: progress bars end at their totals, the map summary prints once, the
``outputs:`` line names what the run wrote, a log or map of the wrong kind is named before any
stage loads."""

from __future__ import annotations

from pathlib import Path

import pytest
import tqdm

from da4ad.cli import main
from da4ad.io.outputs import OutputSet, committed_files, outputs_line
from da4ad.io.progress import SpanBar, along_log


@pytest.fixture()
def bars(monkeypatch: pytest.MonkeyPatch) -> list[tuple[str, float, float | None]]:
    """(desc, n, total) of every enabled tqdm bar when it is first closed."""
    seen: list[tuple[str, float, float | None]] = []
    close = tqdm.tqdm.close

    def record(self: tqdm.tqdm) -> None:
        if not self.disable and not getattr(self, "_recorded", False):
            self._recorded = True
            seen.append((self.desc, self.n, self.total))
        close(self)

    monkeypatch.setattr(tqdm.tqdm, "close", record)
    return seen


class _Frame:
    def __init__(self, stamp_ns: int) -> None:
        self.stamp_ns = stamp_ns


def test_span_bar_ends_at_its_total_or_where_it_stopped(bars: list) -> None:
    frames = [_Frame(int(t * 1e9)) for t in (10.5, 12.0, 13.2)]  # the last frame before the end
    assert [f.stamp_ns for f in along_log(frames, "walk", int(10e9), int(15e9))] == [f.stamp_ns for f in frames]
    with pytest.raises(RuntimeError), SpanBar("stopped", 0, int(4e9)) as bar:
        bar.at(int(1e9))
        raise RuntimeError("stopped early")
    assert bars == [("walk", 5.0, 5.0), ("stopped", 1.0, 4.0)]


def test_outputs_line_lists_what_the_set_committed(tmp_path: Path) -> None:
    with OutputSet(tmp_path, owned=["a.csv", "b.json"]) as out:
        out.write_text("a.csv", "x\n")
        out.write_json("b.json", {})
    (tmp_path / "stray.txt").write_text("not the run's")
    assert committed_files(tmp_path) == ["a.csv", "b.json"]
    with OutputSet(tmp_path, owned=["a.csv", "b.json"]) as out:  # a run that writes less
        out.write_text("a.csv", "y\n")
    assert outputs_line(tmp_path) == f"outputs: {tmp_path} (a.csv)"
    assert committed_files(tmp_path / "none") == []


def test_build_map_bar_has_a_total_and_the_summary_prints_once(input_clip: dict, tmp_path: Path, bars: list,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["build-map", str(input_clip["mapping"]), "--out", str(tmp_path / "map.db")]) == 0
    (desc, n, total), = bars
    assert desc == "build-map map.db" and total and total > 1.0 and n == total
    text = capsys.readouterr()
    assert (text.out + text.err).count(" frames over ") == 1


def test_replay_bar_ends_and_outputs_line_names_every_file(input_clip: dict, tmp_path: Path, bars: list,
                                                           capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "replay"
    assert main(["replay", str(input_clip["online"]), "--map", str(input_clip["map"]), "--out", str(out)]) == 0
    assert bars and all(n == total for _, n, total in bars), bars
    line = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("outputs: ")]
    files = sorted(p.name for p in out.iterdir() if not p.name.startswith("."))
    assert "measurements.csv" in files and "truth.tum" in files
    assert line == [f"outputs: {out} ({', '.join(files)})"]


@pytest.mark.parametrize("command", [["localize", "LOG", "--map", "MAP", "--out", "OUT"],
                                     ["replay", "LOG", "--map", "MAP", "--out", "OUT"],
                                     ["build-map", "LOG", "--out", "OUT"], ["info", "LOG"]])
@pytest.mark.parametrize("wrong", ["log", "map"])
def test_a_file_of_the_wrong_kind_is_named_before_any_stage_loads(
        command: list[str], wrong: str, input_clip: dict, tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    if wrong == "map" and "MAP" not in command:
        pytest.skip("the command reads no map")
    text = tmp_path / "notes.txt"
    text.write_text("not a log, not a map")
    given = {"LOG": text if wrong == "log" else input_clip["online"],
             "MAP": text if wrong == "map" else input_clip["map"], "OUT": tmp_path / "out"}
    assert main([str(given.get(w, w)) for w in command]) == 2
    err = capsys.readouterr().err.strip()
    expected = "not an MCAP file" if wrong == "log" else "not a DA4AD map database"
    assert err.startswith(f"da4ad: error: {text}: {expected}") and "\n" not in err
    assert not (tmp_path / "out").exists()
