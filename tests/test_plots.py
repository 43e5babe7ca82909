"""The replay's plots and Foxglove file as a user reads them: the trajectory's zoomed inset and
mapped road, errors.png's clipped-point markers and clipping note, the baseline in the CDF, the
Foxglove errors plot of errors and the camera frames in its transform tree (read back with the
mcap library, decoded with the protobuf classes, independently of our reader)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from mcap.reader import make_reader
from matplotlib.lines import Line2D

from da4ad import plots
from da4ad.foxglove import ERRORS, IMAGE, TF, FoxgloveOutput, pose_error_class
from da4ad.io.records import CameraFrame, CameraInfo, PoseStamped
from da4ad.io.writer import FoxgloveWriter


def _track(n: int = 400, seed: int = 3) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    s = np.linspace(0.0, 700.0, n)
    truth = np.column_stack([s, 20.0 * np.sin(s / 90.0)])
    fused = truth + rng.normal(0.0, 0.02, truth.shape)
    return truth, fused


def test_plots_module_leaves_matplotlib_backend_alone():
    code = ("import matplotlib; b = matplotlib.rcParams._get_backend_or_none(); import da4ad.plots, sys;"
            " sys.exit(0 if matplotlib.rcParams._get_backend_or_none() == b and 'matplotlib.pyplot' not in sys.modules else 1)")
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0


def test_trajectory_has_a_zoomed_inset_on_the_largest_error_and_the_mapped_road():
    truth, fused = _track()
    fused[123] += [0.3, -0.2]  # the largest error: the inset is centred there
    map_xy = np.vstack([truth[:200:5], truth[250::5]])  # two pieces of road (a gap over ROAD_GAP_M)
    fig = plots.trajectory_figure(truth, fused, fused[::10], map_xy=map_xy,
                                  map_keypoints_xy=truth[::3] + 3.0)
    ax = fig.axes[0]
    insets = [a for a in ax.child_axes if a.get_label() == plots.INSET_LABEL]
    assert len(insets) == 1
    x0, x1 = insets[0].get_xlim()
    y0, y1 = insets[0].get_ylim()
    assert x0 < truth[123, 0] < x1 and y0 < truth[123, 1] < y1
    assert (x1 - x0) < 10.0  # a zoom, not the whole 700 m track
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert "mapped road (map frames)" in labels and "map keypoints" in labels
    road = [ln for ln in ax.get_lines() if ln.get_linewidth() >= 8]
    assert len(road) == 2  # the gap splits the road


def test_trajectory_without_a_map_draws_no_road(tmp_path: Path):
    truth, fused = _track(50)
    fig = plots.trajectory_figure(truth, fused)
    labels = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert "mapped road (map frames)" not in labels
    out = plots.trajectory_plot(tmp_path / "trajectory.png", truth, fused)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def _clipped_lines(ax) -> list[Line2D]:
    return [ln for ln in ax.get_lines() if ln.get_marker() in ("^", "v")]


def test_errors_marks_clipped_points_and_says_it_clips():
    t = np.linspace(0, 60, 1200)
    rng = np.random.default_rng(1)
    err = rng.normal(0, 0.01, (len(t), 3))
    sig = np.full((len(t), 3), 0.01)
    meas_t = t[::10]
    meas = rng.normal(0, 0.01, (len(meas_t), 3))
    meas[5] = [2.0, -1.5, 0.2]  # outliers far beyond the fused range
    fig = plots.error_figure(t, err, sig, meas_t, meas)
    for k, ax in enumerate(fig.axes):
        lim = ax.get_ylim()[1]
        marks = _clipped_lines(ax)
        assert marks, f"panel {k}: no clipped markers"
        ys = np.concatenate([m.get_ydata() for m in marks])
        assert np.all(np.abs(ys) <= lim)  # drawn at the edge, inside the axes
        texts = " ".join(t.get_text() for t in ax.texts)
        assert "clipped at" in texts and "outside" in texts
        legend = [t.get_text() for t in ax.get_legend().get_texts()]
        assert any(s.startswith(plots.CLIPPED_LABEL + ": DA4AD") for s in legend)
        assert "fused ±3σ" in legend


def test_errors_without_outliers_marks_nothing_and_keeps_the_band_in_view():
    t = np.linspace(0, 10, 200)
    err = np.zeros((len(t), 3)) + 0.001
    sig = np.full((len(t), 3), 0.05)  # the band is wider than the errors
    fig = plots.error_figure(t, err, sig)
    for ax in fig.axes:
        assert not _clipped_lines(ax)
        assert ax.get_ylim()[1] >= 3 * 0.05 * (np.degrees(1.0) if ax is fig.axes[2] else 1.0)
        assert "outside" not in " ".join(x.get_text() for x in ax.texts)


def test_cdf_draws_every_curve_given():
    curves = {"fused": np.abs(np.random.default_rng(0).normal(0, 0.02, 500)),
              "DA4AD (visual only)": np.r_[np.abs(np.random.default_rng(1).normal(0, 0.05, 90)), np.nan],
              "SIFT+PnP baseline (visual only)": np.abs(np.random.default_rng(2).normal(0, 0.2, 70))}
    fig = plots.cdf_figure(curves)
    labels = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert labels == ["fused (500)", "DA4AD (visual only) (90)", "SIFT+PnP baseline (visual only) (70)"]


def test_report_cdf_includes_the_baseline_when_the_table_has_it(tmp_path: Path, monkeypatch):
    """report._write_plots passes the baseline's errors to the CDF when the record has any."""
    from da4ad import report
    from da4ad.io.poses import PoseTrack
    from da4ad.io.records import FilterStatus

    n, m = 200, 20
    t = np.arange(n, dtype=np.int64) * 50_000_000
    xy = np.column_stack([np.linspace(0, 50, n), np.zeros(n)])
    track = PoseTrack(t, np.column_stack([xy, np.zeros(n)]), np.tile([0, 0, 0, 1.0], (n, 1)))
    mt = t[::10]
    est_m = np.column_stack([xy[::10] + 0.05, np.zeros(m)])
    rec = report.ReplayRecord(
        t=t, est=np.column_stack([xy + 0.01, np.zeros(n)]), cov3=np.tile(np.eye(3) * 1e-3, (n, 1, 1)),
        status=np.full(n, int(FilterStatus.VALID)), meas_t=mt, meas_est=est_m, meas_available=np.ones(m, bool),
        meas_accepted=np.ones(m, bool), meas_nis=np.ones(m), timings={"total_ms": np.ones(m)}, truth=track,
        counters={}, diagnostics={}, wall_s=1.0, log_span_s=10.0,
        info={"log": "x.mcap", "map": "m.db", "interrupted": False, "cameras": ["front"], "estimator": "Eskf",
              "latency_mode": "fixed"},
        baseline_t=mt, baseline_est=est_m + 0.1, baseline_available=np.r_[np.ones(m - 2, bool), False, False])
    seen: dict[str, np.ndarray] = {}
    real = plots.cdf_plot

    def spy(path, curves, *a, **k):
        seen.update(curves)
        return real(path, curves, *a, **k)

    monkeypatch.setattr(report.plots, "cdf_plot", spy)
    report.write_report(tmp_path, rec)
    assert set(seen) == {"fused", "DA4AD (visual only)", "SIFT+PnP baseline (visual only)"}
    assert len(seen["SIFT+PnP baseline (visual only)"]) == m - 2  # answered frames only
    assert (tmp_path / "error_cdf.png").stat().st_size > 0


# ----------------------------------------------------------------------------- Foxglove


def _pose(stamp: int, x: float, yaw: float, cov: bool = True) -> PoseStamped:
    q = np.array([0.0, 0.0, np.sin(yaw / 2), np.cos(yaw / 2)])
    return PoseStamped(stamp, np.array([x, 0.0, 0.0]), q, covariance=np.diag([1e-4, 4e-4, 1, 1, 1, 1e-6]) if cov else None)


def _camera(name: str, y: float) -> CameraInfo:
    T = np.eye(4)
    T[:3, :3] = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float)  # optical -> FLU
    T[:3, 3] = [1.5, y, 1.4]
    return CameraInfo(name, 64, 32, np.array([[50, 0, 32], [0, 50, 16], [0, 0, 1.0]]), T)


def _read(path: Path) -> dict[str, list[tuple[int, bytes, str]]]:
    out: dict[str, list[tuple[int, bytes, str]]] = {}
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=True):
            out.setdefault(channel.topic, []).append((message.log_time, message.data, schema.name))
    return out


def test_foxglove_file_has_camera_frames_and_an_errors_topic_of_errors(tmp_path: Path):
    cams = [_camera("front", 0.0), _camera("left", 0.4)]
    with FoxgloveWriter(tmp_path / "fox.mcap") as w:
        fox = FoxgloveOutput(w, ellipse_every=5)
        for k in range(101):  # truth at 100 Hz along x, yaw 0
            fox.truth(_pose(k * 10_000_000, 0.01 * k * 10, 0.0, cov=False))
        for k in range(200):  # fused at 200 Hz: 5 cm ahead, 0.01 rad of yaw error
            fox.odometry(_pose(k * 5_000_000, 0.05 * k + 0.05, 0.01))
        for k in range(3):
            for c in cams:
                fox.image(CameraFrame(k * 100_000_000, c.name, np.zeros((32, 64, 3), np.uint8), c))
        layout_path = fox.finish(tmp_path / "layout.json", [c.name for c in cams])
    msgs = _read(tmp_path / "fox.mcap")
    tfs = [FrameTransform.FromString(d) for _, d, _ in msgs[TF]]
    children = {t.child_frame_id: t for t in tfs if t.parent_frame_id == "base_link"}
    assert set(children) == {"camera_front", "camera_left"}  # once each
    assert sum(t.parent_frame_id == "base_link" for t in tfs) == 2
    left = children["camera_left"]
    assert (left.translation.x, left.translation.y, left.translation.z) == pytest.approx((1.5, 0.4, 1.4))
    q = np.array([left.rotation.x, left.rotation.y, left.rotation.z, left.rotation.w])
    from scipy.spatial.transform import Rotation
    np.testing.assert_allclose(Rotation.from_quat(q).as_matrix(), cams[1].T_body_camera[:3, :3], atol=1e-9)
    img = CompressedImage.FromString(msgs[IMAGE.format(camera="left")][0][1])
    assert img.frame_id == "camera_left"  # the frame the transform names

    errs = [pose_error_class().FromString(d) for _, d, _ in msgs[ERRORS]]
    assert msgs[ERRORS][0][2] == "da4ad.PoseError" and len(errs) >= 40
    assert all(e.longitudinal_m == pytest.approx(0.05, abs=1e-9) for e in errs)
    assert all(abs(e.lateral_m) < 1e-9 for e in errs)
    assert all(e.yaw_deg == pytest.approx(np.degrees(0.01), abs=1e-9) for e in errs)
    assert all(e.sigma3_lateral_m == pytest.approx(3 * 0.02) for e in errs)
    assert all(e.sigma3_yaw_deg == pytest.approx(np.degrees(3e-3)) for e in errs)

    layout = json.loads(Path(layout_path).read_text())["configById"]
    paths = [p["value"] for p in layout["Plot!errors"]["paths"] + layout["Plot!yaw_error"]["paths"]]
    assert paths and all(p.startswith(ERRORS + ".") for p in paths)
    fields = {f.name for f in pose_error_class().DESCRIPTOR.fields}
    assert {p.split(".", 1)[1] for p in paths} <= fields


def test_foxglove_without_truth_writes_no_errors(tmp_path: Path):
    with FoxgloveWriter(tmp_path / "fox.mcap") as w:
        fox = FoxgloveOutput(w)
        for k in range(20):
            fox.odometry(_pose(k * 5_000_000, 0.05 * k, 0.0))
        assert fox.errors() == 0
        fox.finish(tmp_path / "layout.json", [])
    assert ERRORS not in _read(tmp_path / "fox.mcap")
