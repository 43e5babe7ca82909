"""Progress bars with a total known before the loop, ending at it: evaluate's held-out frames (in
seconds of log) and a training cache's walk along the route (in metres)."""

from __future__ import annotations

from pathlib import Path

import pytest
from tqdm import tqdm

import da4ad.visual_meas.dataset as dataset
import da4ad.visual_meas.evaluate as evaluate
from da4ad.visual_meas.config import DataConfig, SplitConfig


def test_held_out_frames_bar_ends_at_its_total_when_capped(sim_data: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    bars: list[evaluate.SpanBar] = []

    class Recorded(evaluate.SpanBar):
        def __init__(self, *args: object, **kwargs: object) -> None:
            super().__init__(*args, **kwargs)  # type: ignore[arg-type]
            bars.append(self)

    monkeypatch.setattr(evaluate, "SpanBar", Recorded)
    _, trials = dataset.read_manifest(sim_data)
    route = dataset.route_coordinate(sim_data)
    split = SplitConfig(held_out_fraction=0.5, held_out_margin_m=0.0)
    frames = list(evaluate.held_out_frames(trials[1].path, ["front"], route, split, 1, 1, progress=True))
    assert len(frames) == 1  # capped at one frame: the walk stops early, its work is done
    (bar,) = bars
    assert bar.total_s > 0.0
    assert bar.bar.n == pytest.approx(bar.total_s)


def test_cache_bars_end_at_their_totals(sim_data: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    bars: list[tqdm] = []
    made = dataset._route_bar

    def recorded(*args: object, **kwargs: object) -> tqdm:
        bar = made(*args, **kwargs)  # type: ignore[arg-type]
        bars.append(bar)
        return bar

    monkeypatch.setattr(dataset, "_route_bar", recorded)
    conf = DataConfig(map_spacing_m=1.0, online_spacing_m=1.0,
                      split=SplitConfig(held_out_fraction=0.1, held_out_margin_m=0.0))
    dataset.build_cache(sim_data, conf, tmp_path / "cache", progress=True)
    assert len(bars) == 2  # the map frames and trial 1
    for bar in bars:
        assert bar.total > 0.0
        assert bar.n == pytest.approx(bar.total)
