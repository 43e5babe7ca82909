"""The filter's archive of update results (fusion.history.ResultArchive) gives back what it
was given, in order, across chunks of columns; a replay's update_results() do not depend on
when the archive packs."""

from __future__ import annotations

import math

from da4ad.fusion.dataset import run_dataset
from da4ad.fusion.eskf import Eskf
from da4ad.fusion.history import ResultArchive
from da4ad.fusion.updaters import Outcome, UpdateResult
from fusion_testkit import drive_dataset, matched_config


def test_archive_round_trip_across_chunks() -> None:
    given = [UpdateResult("visual", 10, Outcome.ACCEPTED, 1.25, 3, (0.1, -0.2, 0.3)),
             UpdateResult("visual", 11, Outcome.INVALID),
             UpdateResult("visual", 12, Outcome.SKIPPED, 7.5, 3),  # compared, not gated: no innovation
             UpdateResult("gnss", 12, Outcome.REJECTED, math.inf, 2, (5.0, float("nan"))),
             UpdateResult("height", 13, Outcome.ACCEPTED, 0.5, 1, (-0.7,)),
             UpdateResult("nonholonomic", 14, Outcome.SKIPPED),
             UpdateResult("level", 2 ** 62, Outcome.ACCEPTED, 2.0, 2, (1e-300, -1e300)),
             UpdateResult("gnss", 15, Outcome.NOT_AVAILABLE)]
    archive = ResultArchive(chunk=3)
    archive.append(given[0])
    archive.extend(given[1:4])
    archive.extend(given[4:])
    assert len(archive) == len(given)
    back = archive.results()
    assert [repr(r) for r in back] == [repr(r) for r in given]
    assert all(type(b.outcome) is Outcome and type(b.nis) is float for b in back)


def test_replay_results_independent_of_packing() -> None:
    ds, _ = drive_dataset(30.0, seed=4, clip_s=5.0)
    cfg = matched_config(time={"history_s": 0.5, "max_measurement_delay_s": 0.2})  # records let go
    # early: most results archived
    small = Eskf(cfg, ds.height_map)
    small._archived.chunk = 7
    a = run_dataset(small, ds).update_results
    b = run_dataset(Eskf(cfg, ds.height_map), ds).update_results
    assert len(small._archived) > 50
    assert [repr(r) for r in a] == [repr(r) for r in b]
