"""evaluate writes Tables 1 and 2 (JSON, markdown, per-frame CSVs) on the held-out part of a
simulated clip; localize writes its CSV and summary; the drifting prior's statistics; the CLI
parses the new subcommands."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest

from da4ad.cli import build_parser
from da4ad.visual_meas.config import DriftConfig, EvaluateConfig, PriorConfig, SplitConfig
from da4ad.visual_meas.dataset import RouteCoordinate
from da4ad.visual_meas.evaluate import chained_prior, drift_step, localize_log, main
from da4ad.core.se2 import compose_offset_matrix, planar_pose
from da4ad.visual_meas.frames import ground_truth_track


@pytest.fixture(scope="module")
def evaluation(sim_data, sim_map, fresh_weights_file, tmp_path_factory):
    out = tmp_path_factory.mktemp("eval")
    conf = EvaluateConfig(frame_stride=4, split=SplitConfig(held_out_fraction=0.5, held_out_margin_m=0.0),
                          methods=["da4ad_1cam", "sift_1cam"], localizer={"na_max_std": []},
                          prior=PriorConfig(mode="uniform"))
    path = main(conf, sim_data, sim_map, out, fresh_weights_file, progress=False)
    return out, json.loads(path.read_text())


def test_evaluate_writes_the_tables(evaluation, sim_data) -> None:
    out, res = evaluation
    assert (out / "evaluation.md").is_file() and (out / "map_fps.db").is_file()
    md = (out / "evaluation.md").read_text()
    for heading in ("Table 1", "Table 2", "NEES", "Latency", "WFPS + reduce", "FPS + weighted", "SIFT + PnP, 1 camera"):
        assert heading in md
    for col in ("N/A %", "horiz RMS", "<0.1m %", "long RMS", "lat RMS", "yaw RMS°", "<0.6° %"):
        assert col in md
    methods = res["methods"]
    assert set(methods) == {"da4ad_1cam", "sift_1cam", "table2_wfps_reduce", "table2_wfps_weighted",
                            "table2_fps_reduce", "table2_fps_weighted"}
    assert res["na_check"] == {"na_max_std": [], "source": "config"}  # the limits the rows ran with
    n = res["frames"]
    assert n >= 2
    for name, m in methods.items():
        assert set(m["rows"]) == {"afternoon", "overall"}
        assert m["rows"]["overall"]["frames"] == n
        rows = list(csv.DictReader(open(out / f"frames_{name}.csv")))
        assert len(rows) == n
    # every evaluated frame lies on the held-out segment of the route
    route = RouteCoordinate(ground_truth_track(sim_data / "00_map_noon.mcap"))
    rows = list(csv.DictReader(open(out / "frames_da4ad_1cam.csv")))
    s = route.arc_length(np.array([[float(r["gt_x"]), float(r["gt_y"])] for r in rows]),
                         np.array([float(r["gt_yaw"]) for r in rows]))
    assert np.all(s >= res["held_out"]["start_m"])
    # each cascade level's estimate and raw std where the frame reached the matcher; the final
    # level's estimate is the frame's offset
    matched = [r for r in rows if r["level2_std_x_m"] != ""]
    assert matched
    for r in matched:
        assert float(r["level2_dx"]) == pytest.approx(float(r["dx"]), abs=1e-6)
        assert float(r["level0_std_x_m"]) > 0
    # the one-camera DA4AD row is the WFPS + reduce row of Table 2 (the same run)
    assert methods["table2_wfps_reduce"]["rows"] == methods["da4ad_1cam"]["rows"]
    # priors are shared by every method: same true offsets frame by frame
    a = list(csv.DictReader(open(out / "frames_sift_1cam.csv")))
    assert [r["true_dx"] for r in a] == [r["true_dx"] for r in rows]
    assert res["maps"]["main"]["mb_per_km_da4ad"] > 0
    assert res["held_out"]["route_log"].endswith("00_map_noon.mcap")  # the default route reference


def _se2(x: float, y: float, yaw: float) -> np.ndarray:
    T = np.eye(4)
    T[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
    T[:2, 3] = [x, y]
    return T


def test_chained_prior_kinematics() -> None:
    # the previous estimate is off by e in its body frame; the truth moves 10 m ahead and turns
    T0, T1 = _se2(5.0, -2.0, 0.3), _se2(5.0 + 10 * math.cos(0.3), -2.0 + 10 * math.sin(0.3), 0.5)
    e = np.array([0.2, -0.1, math.radians(1.0)])
    est = compose_offset_matrix(T0, e)
    prior = chained_prior(est, T0, T1, np.zeros(3))
    # the estimate moves by the body-frame increment (10 m ahead, 0.2 rad left), its error with it
    np.testing.assert_allclose(prior, compose_offset_matrix(est, np.array([10.0, 0.0, 0.2])), atol=1e-12)
    np.testing.assert_allclose(planar_pose(chained_prior(T0, T0, T1, np.zeros(3))), planar_pose(T1), atol=1e-12)
    # the noise is an offset in the prior's body frame
    n = np.array([0.05, 0.02, 0.01])
    np.testing.assert_allclose(chained_prior(T0, T0, T1, n), compose_offset_matrix(T1, n), atol=1e-12)


def test_evaluate_chained_prior(sim_data, sim_map, fresh_weights_file, tmp_path) -> None:
    conf = EvaluateConfig(frame_stride=4, split=SplitConfig(held_out_fraction=0.5, held_out_margin_m=0.0),
                          methods=["da4ad_1cam", "sift_1cam"], table2=False, localizer={"na_max_std": []},
                          prior=PriorConfig(mode="chained", sigma_m=0.0, sigma_deg=0.0))
    res = json.loads(main(conf, sim_data, sim_map, tmp_path, fresh_weights_file, progress=False).read_text())
    assert res["config"]["prior"]["mode"] == "chained" and res["frames"] >= 3
    for name in ("da4ad_1cam", "sift_1cam"):
        rows = list(csv.DictReader(open(tmp_path / f"frames_{name}.csv")))
        v = lambda r, *keys: np.array([float(r[k]) for k in keys])  # noqa: E731
        for a, b in zip(rows, rows[1:]):
            # noise-free: the prior is the previous estimate moved by the true increment (planar
            # check of the 3-D composition: the simulated roads tilt by a few degrees at most)
            expect = planar_pose(chained_prior(_se2(*v(a, "x", "y", "yaw")), _se2(*v(a, "gt_x", "gt_y", "gt_yaw")),
                                                _se2(*v(b, "gt_x", "gt_y", "gt_yaw")), np.zeros(3)))
            np.testing.assert_allclose(v(b, "prior_x", "prior_y"), expect[:2], atol=5e-3)
            assert abs(float(b["prior_yaw"]) - expect[2]) < 1e-3
    # each method follows its own estimates: after the shared first frame the priors part
    da, sf = (list(csv.DictReader(open(tmp_path / f"frames_{n}.csv"))) for n in ("da4ad_1cam", "sift_1cam"))
    assert da[0]["prior_x"] == sf[0]["prior_x"] and any(a["prior_x"] != b["prior_x"] for a, b in zip(da, sf))


def test_localize_log(sim_data, sim_map, fresh_weights_file, tmp_path) -> None:
    path = localize_log(sim_data / "01_afternoon.mcap", sim_map, tmp_path, ["front"],
                        DriftConfig(sigma_m=0.1, tau_s=None), {"na_max_std": []}, fresh_weights_file, stride=3,
                        progress=False)
    s = json.loads(path.read_text())
    rows = list(csv.DictReader(open(tmp_path / "localize.csv")))
    assert s["frames"] == len(rows) >= 5 and s["cameras"] == ["front"]
    assert "horizontal_rms" in s["accuracy"] and s["latency_ms"]["total_ms"]["n"] == len(rows)
    # the prior error drifts: consecutive true offsets differ, by a random-walk step
    dx = np.array([float(r["true_dx"]) for r in rows])
    assert np.all(np.diff(dx) != 0.0) and np.abs(np.diff(dx)).max() < 0.5
    chained = localize_log(sim_data / "01_afternoon.mcap", sim_map, tmp_path / "c", ["front"],
                           DriftConfig(mode="chained"), {"na_max_std": []}, fresh_weights_file, stride=3,
                           progress=False)
    assert json.loads(chained.read_text())["drift"]["mode"] == "chained"


def test_drift_statistics() -> None:
    rng = np.random.default_rng(0)
    gm = DriftConfig(sigma_m=0.05, sigma_deg=0.05, tau_s=20.0)
    e, xs = np.zeros(3), []
    for _ in range(20000):
        e = drift_step(e, 0.1, gm, rng)
        xs.append(e.copy())
    xs = np.array(xs)[2000:]
    # stationary std of a Gauss-Markov process: sigma * sqrt(tau / 2)
    assert xs[:, 0].std() == pytest.approx(0.05 * math.sqrt(10.0), rel=0.15)
    rw = DriftConfig(sigma_m=0.05, tau_s=None)
    ends = []
    for k in range(400):
        r = np.random.default_rng(k)
        e = np.zeros(3)
        for _ in range(100):
            e = drift_step(e, 0.1, rw, r)
        ends.append(e[0])
    assert np.std(ends) == pytest.approx(0.05 * math.sqrt(10.0), rel=0.15)  # sigma * sqrt(t)


def test_cli_parses_the_new_commands() -> None:
    p = build_parser()
    a = p.parse_args(["train", "DATA", "--out", "w.safetensors", "--resume", "--iterations", "5"])
    assert a.resume and a.iterations == 5 and a.func.__name__ == "cmd_train"
    a = p.parse_args(["build-map", "log.mcap", "--out", "m.db", "--cameras", "rig3", "--keypoints", "fps"])
    assert a.cameras == ["rig3"] and a.keypoints == "fps" and a.func.__name__ == "cmd_build_map"
    a = p.parse_args(["localize", "log.mcap", "--map", "m.db", "--out", "d", "--prior-drift", "0.1,0.2"])
    assert a.prior_drift == (0.1, 0.2) and a.func.__name__ == "cmd_localize"
    a = p.parse_args(["evaluate", "DATA", "--map", "m.db", "--out", "d", "--trials", "1,2", "--no-table2"])
    assert a.trials == [1, 2] and a.no_table2 and a.func.__name__ == "cmd_evaluate"
    a = p.parse_args(["evaluate", "DATA", "--map", "m.db", "--out", "d", "--prior", "chained",
                      "--methods", "da4ad_1cam,sift_1cam"])
    assert a.prior == "chained" and a.methods == ["da4ad_1cam", "sift_1cam"]
