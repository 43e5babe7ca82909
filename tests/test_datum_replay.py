"""The datum a replay places GNSS through (io/datum.py resolve_datum, da4ad.source.replay_datum):
a log with its own datum replays byte for byte as before whatever the profile and the map say; the
same log without its datum metadata takes the map's (stored by build-map) and replays the same;
without a map the first fix is a local origin; no datum anywhere with a map is a one-line error."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pytest

from da4ad.io.errors import InputError
from da4ad.io.geodesy import DATUM_METADATA
from da4ad.io.profile import SensorProfile
from da4ad.io.reader import LogReader
from da4ad.replay_config import load_replay_config
from da4ad.replay import main as replay
from da4ad.sim.config import load_sim_config
from da4ad.sim.drive import main as simulate
from da4ad.visual_meas.mapdb import DATUM_META, MapDB
from da4ad.visual_meas.config import load_mapping_config
from da4ad.visual_meas.mapping import main as build_map, read_report
from log_testkit import rewrite_log  # tests/log_testkit.py (importable: tests/conftest.py)

DURATION_S = 3.0


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("datum")
    cfg = load_sim_config(None, {"route": {"length_m": 300.0}, "drive": {"start_still_s": 0.0, "accel_mps2": 4.0},
                                 "gnss": {"rate_hz": 10.0, "outage_rate_per_min": 0.0},
                                 "lidar": {"beams": 16, "azimuth_steps": 512}})
    simulate(cfg, root / "logs", trials=[0], duration_s=DURATION_S, progress=False)
    log = sorted((root / "logs").glob("00_*.mcap"))[0]
    conf = load_mapping_config(None, {"spacing_m": 1.0})
    map_path = build_map(conf, log, root / "map.db", progress=False)
    bare = rewrite_log(log, root / "bare.mcap", drop_metadata={DATUM_METADATA})  # as another tool writes it
    return {"root": root, "log": log, "map": map_path, "bare": bare}


def _replay(world: dict[str, Path], name: str, log: Path, map_path: Path | None,
            profile: SensorProfile | None = None) -> tuple[bytes, dict]:
    out = world["root"] / name
    metrics = replay(log, map_path, out, load_replay_config(None), progress=False, profile=profile)
    return (out / "fused.tum").read_bytes(), json.loads(metrics.read_text())


def test_the_map_stores_the_mapping_logs_datum(world):
    with LogReader(world["log"]) as reader:
        own = reader.datum
    with MapDB.open(world["map"]) as db:
        choice = db.datum
    assert choice is not None and choice.source == "log" and choice.datum == own
    assert "the log's datum metadata" in read_report(world["map"]).text()
    with LogReader(world["bare"]) as reader:
        assert reader.datum is None and DATUM_METADATA not in reader.metadata()


def test_da4ad_profile_notes_a_missing_datum(world):
    from da4ad.inspect_log import guess_profile, inspect_log

    note = "GNSS needs a datum: from the map (build-map estimates it from the reference poses) or set gnss.datum"
    own, bare = (guess_profile(inspect_log(world[k])) for k in ("log", "bare"))
    assert note not in own.notes and "datum metadata places" in own.comments["gnss.datum"]
    assert note in bare.notes and bare.data["gnss"]["datum"] is None


def test_a_log_with_its_own_datum_is_unchanged(world):
    plain, m = _replay(world, "plain", world["log"], world["map"])
    assert m["info"]["datum"]["source"] == "log"
    # a profile datum and a map datum elsewhere do not move a log that has its own
    other = world["root"] / "other.db"
    other.write_bytes(world["map"].read_bytes())
    with MapDB.open(other, writable=True) as db:
        db.set_meta(DATUM_META, {"lat": 10.0, "lon": 20.0, "h": 0.0, "source": "estimated", "note": ""})
    prof = SensorProfile.model_validate({"gnss": {"datum": {"latitude": -30.0, "longitude": 150.0,
                                                            "altitude": 5.0}}})
    again, m2 = _replay(world, "again", world["log"], other, prof)
    assert again == plain and m2["info"]["datum"]["source"] == "log"
    # the log without its datum: the map's, which is the mapping log's, gives the same bytes
    bare, m3 = _replay(world, "bare", world["bare"], world["map"])
    assert m3["info"]["datum"]["source"] == "map" and bare == plain
    assert m3["faults"]["estimator"]["accepted"]["gnss"] == m["faults"]["estimator"]["accepted"]["gnss"]
    # the profile's datum comes before the map's
    _, m4 = _replay(world, "profile", world["bare"], other, prof)
    assert m4["info"]["datum"]["source"] == "profile" and m4["info"]["datum"]["lat"] == -30.0


def test_without_a_map_the_first_fix_is_a_local_origin(world, caplog):
    with caplog.at_level(logging.WARNING, logger="da4ad.replay"):
        tum, m = _replay(world, "mapless", world["bare"], None)
    d = m["info"]["datum"]
    assert d["source"] == "first_fix" and "local ENU frame" in d["note"] and "local ENU frame" in caplog.text
    t = np.array([[float(v) for v in line.split()] for line in tum.decode().splitlines()])
    assert len(t) > 100 and np.isfinite(t).all()
    assert np.hypot(*t[0, 1:3]) < 10.0  # near the first fix, not the map's origin
    assert m["faults"]["estimator"]["accepted"]["gnss"] > 5
    _, own = _replay(world, "mapless_own", world["log"], None)
    assert own["info"]["datum"]["source"] == "log"


def test_no_datum_anywhere_with_a_map_is_one_line(world):
    old = world["root"] / "old.db"
    old.write_bytes(world["map"].read_bytes())
    with MapDB.open(old, writable=True) as db:
        db._con.execute("DELETE FROM meta WHERE key = ?", (DATUM_META,))  # a map from before datums
        db.commit()
    with MapDB.open(old) as db:
        assert db.datum is None  # an old map stays readable
    with pytest.raises(InputError, match=r"bare.mcap: GNSS on /gnss/fix needs a datum: .*gnss.datum") as err:
        _replay(world, "nodatum", world["bare"], old)
    assert "\n" not in str(err.value) and not (world["root"] / "nodatum").exists()
