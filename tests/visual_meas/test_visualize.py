"""`da4ad visualize` (visual_meas/visualize.py): PCA colours, the figures on the session's
simulated clip and map (conftest: sim_data, sim_map, fresh_weights_file), and bad input."""

from __future__ import annotations

import shutil
import sqlite3
from pathlib import Path

import cv2
import numpy as np
import pytest

from da4ad.cli import main as cli_main
from da4ad.io.errors import InputError, MapError
from da4ad.visual_meas.frames import ground_truth_track
from da4ad.visual_meas.visualize import (DEFAULT_DPI, FIGSIZE_IN, even_stamps, find_mapping_log, main,
                                         pca_colours, upsample)

DPI = 40  # small figures: the pixel size is FIGSIZE_IN x dpi whatever the dpi, and drawing is faster
ONLINE = "01_afternoon.mcap"


def expected_shape(dpi: int) -> tuple[int, int, int]:
    return (round(FIGSIZE_IN[1] * dpi), round(FIGSIZE_IN[0] * dpi), 3)


# ---- pca_colours -------------------------------------------------------------------------------

def test_pca_colours_shape_dtype_and_determinism() -> None:
    rng = np.random.default_rng(0)
    desc = rng.normal(size=(8, 12, 20)).astype(np.float32)
    c = pca_colours(desc)
    assert c.shape == (12, 20, 3) and c.dtype == np.uint8
    assert np.array_equal(c, pca_colours(desc.copy()))
    # the robust normalisation uses the whole 0..255 range on every channel of a rich map
    assert np.all(c.reshape(-1, 3).min(axis=0) == 0) and np.all(c.reshape(-1, 3).max(axis=0) == 255)
    # the components' signs come from the data, not from the SVD's pixel order: shuffled pixels
    # get the same colours (up to a rounding step)
    perm = rng.permutation(20)
    assert np.abs(pca_colours(desc[:, :, perm]).astype(int) - c[:, perm].astype(int)).max() <= 1
    # negated descriptors: same components, negated projections, mirrored colours
    assert np.abs(pca_colours(-desc).astype(int) + c.astype(int) - 255).max() <= 1


def test_pca_colours_follow_the_axis_the_descriptors_vary_along() -> None:
    H, W = 10, 32
    angle = np.linspace(0.0, np.pi / 2, W)  # unit descriptors rotating in one plane along x
    desc = np.zeros((8, H, W))
    desc[0], desc[1] = np.cos(angle)[None, :], np.sin(angle)[None, :]
    c = pca_colours(desc).astype(int)
    assert np.all(c == c[:1])  # no change along y
    first = c[0, :, 0]  # the first component runs monotonically along x from 0 to 255
    assert first[0] in (0, 255) and first[-1] == 255 - first[0]
    assert np.all(np.diff(first) >= 0) or np.all(np.diff(first) <= 0)
    assert np.ptp(first) == 255
    # the same along y: colours vary down the image, constant across it
    cy = pca_colours(np.transpose(desc, (0, 2, 1))).astype(int)
    assert np.all(cy == cy[:, :1]) and np.ptp(cy[:, 0, 0]) == 255


def test_pca_colours_constant_map_is_grey_and_bad_shapes_raise() -> None:
    c = pca_colours(np.ones((8, 4, 6)))
    assert np.all(c == 128)
    with pytest.raises(InputError, match="pca_colours"):
        pca_colours(np.zeros((8, 4)))
    with pytest.raises(InputError, match="non-finite"):
        pca_colours(np.full((8, 2, 2), np.nan))


def test_upsample_and_even_stamps() -> None:
    m = np.arange(12, dtype=np.float32).reshape(3, 4)
    up = upsample(m, 16, 12)
    assert up.shape == (12, 16)
    # bilinear with half-pixel centres: the mean of 4x4 blocks is the cell value inside
    assert up[4:8, 4:8].mean() == pytest.approx(m[1, 1], abs=0.3)
    assert up.min() >= m.min() and up.max() <= m.max()
    assert even_stamps(0, 1000, 4) == [125, 375, 625, 875]
    with pytest.raises(InputError, match="frames"):
        even_stamps(0, 1000, 0)


# ---- end to end on the simulated clip -------------------------------------------------------------

def test_figures_on_the_simulated_clip(sim_data: Path, sim_map: Path, fresh_weights_file: Path, tmp_path: Path) -> None:
    log = sim_data / ONLINE
    track = ground_truth_track(log)
    paths = main(log, sim_map, tmp_path / "fig", frames=2, weights=fresh_weights_file, dpi=DPI)
    assert len(paths) == 2
    stamps = [int(p.stem.rsplit("_", 1)[1]) for p in paths]
    assert stamps == sorted(stamps) and stamps[0] != stamps[1]
    assert all(track.start_ns <= s <= track.end_ns for s in stamps)
    for p in paths:
        img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        assert img is not None and img.shape == expected_shape(DPI)
        assert img.std() > 10  # not a blank canvas
    # --stamps: the first frame at or after the stamp
    again = main(log, sim_map, tmp_path / "one", stamps=[stamps[1] - 1], weights=fresh_weights_file, dpi=DPI)
    assert [p.name for p in again] == [paths[1].name]


def test_panels_use_the_mapping_log_and_fall_back_to_a_blank_canvas(sim_data: Path, sim_map: Path,
                                                                      fresh_weights_file: Path, tmp_path: Path) -> None:
    from da4ad.visual_meas.config import PriorConfig
    from da4ad.visual_meas.evaluate import draw_prior
    from da4ad.visual_meas.frames import posed_frames
    from da4ad.visual_meas.localizer import Localizer
    from da4ad.visual_meas.mapdb import MapDB
    from da4ad.visual_meas.visualize import frame_panels

    log = sim_data / ONLINE
    with MapDB.open(sim_map) as db:
        meta = db.meta
    source = find_mapping_log(meta, sim_map, log)
    assert source == sim_data / "00_map_noon.mcap"  # beside the online log, not the map
    lonely = tmp_path / "alone" / ONLINE
    lonely.parent.mkdir()
    shutil.copy(log, lonely)
    assert find_mapping_log(meta, sim_map, lonely) is None
    with pytest.raises(InputError, match="mapping log not found"):
        find_mapping_log(meta, sim_map, log, tmp_path / "nope.mcap")

    pf = next(iter(posed_frames(log, ["front"], spacing_m=0.0)))
    T_prior, d = draw_prior(pf.T_world_body, np.random.default_rng(3), PriorConfig())
    with Localizer(sim_map, fresh_weights_file, {"na_max_std": []}) as loc:
        p = frame_panels(loc, pf, "front", T_prior, d, source)
        blank = frame_panels(loc, pf, "front", T_prior, d, None)
    info = pf.cameras["front"]
    assert p.map_frame is not None and p.map_source == "00_map_noon.mcap"
    assert p.map_image is not None and p.map_image.shape == (info.height, info.width, 3)
    assert blank.map_image is None and blank.map_source == ""
    for s in (2, 4, 8):
        assert p.heat[s].shape == (info.height, info.width)
        assert 0.0 <= p.heat[s].min() and p.heat[s].max() <= 1.0
        assert p.pca[s].shape == (info.height // s, info.width // s, 3)
        uv, w, n = p.map_keypoints[s]
        # in the map image, every keypoint lies where it was selected: all project into view
        assert n > 0 and len(uv) == n and np.all((w >= 0) & (w <= 1))
        uv_on, _, n_on = p.online_keypoints[s]
        assert n_on == n and 0 < len(uv_on) <= n
        assert np.all((uv_on >= -0.5) & (uv_on < [info.width - 0.5, info.height - 0.5]))
    assert p.measurement.marginals and "x_grid" in p.measurement.marginals
    # the blank-canvas fallback still draws a full-size figure
    from da4ad.visual_meas.visualize import draw_figure
    out = draw_figure(blank, tmp_path / "blank.png", DPI)
    assert cv2.imread(str(out)).shape == expected_shape(DPI)
    assert FIGSIZE_IN[0] * DEFAULT_DPI <= 1600  # the default figure stays a reasonable size


# ---- bad input -----------------------------------------------------------------------------------

def test_bad_input_raises_our_errors(sim_data: Path, sim_map: Path, fresh_weights_file: Path, tmp_path: Path) -> None:
    with pytest.raises(InputError, match="online log not found"):
        main(tmp_path / "missing.mcap", sim_map, tmp_path / "o", weights=fresh_weights_file)
    junk = tmp_path / "junk.db"
    junk.write_text("not a database\n")
    with pytest.raises(MapError, match="not a DA4AD map"):
        main(sim_data / ONLINE, junk, tmp_path / "o", weights=fresh_weights_file)
    other = tmp_path / "other.db"  # a valid SQLite file of another application
    con = sqlite3.connect(other)
    con.execute("CREATE TABLE t (x)")
    con.commit()
    con.close()
    with pytest.raises(MapError, match="not a DA4AD map"):
        main(sim_data / ONLINE, other, tmp_path / "o", weights=fresh_weights_file)
    with pytest.raises(MapError, match="map file not found"):
        main(sim_data / ONLINE, tmp_path / "nomap.db", tmp_path / "o", weights=fresh_weights_file)
    with pytest.raises(InputError, match="no camera 'rear'"):
        main(sim_data / ONLINE, sim_map, tmp_path / "o", camera="rear", weights=fresh_weights_file)
    with pytest.raises(InputError, match="frames"):
        main(sim_data / ONLINE, sim_map, tmp_path / "o", frames=0, weights=fresh_weights_file)


def test_cli_prints_one_line_and_exits_nonzero(sim_data: Path, sim_map: Path, tmp_path: Path, capsys) -> None:
    junk = tmp_path / "junk.db"
    junk.write_text("not a database\n")
    for args in (["visualize", str(tmp_path / "missing.mcap"), "--map", str(sim_map), "--out", str(tmp_path)],
                 ["visualize", str(sim_data / ONLINE), "--map", str(junk), "--out", str(tmp_path)]):
        assert cli_main(args) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("da4ad: error: ")
    with pytest.raises(SystemExit) as exc:  # --frames and --stamps exclude each other
        cli_main(["visualize", "x.mcap", "--map", "m.db", "--out", "o", "--frames", "2", "--stamps", "5"])
    assert exc.value.code != 0


def test_cli_writes_the_figures(sim_data: Path, sim_map: Path, fresh_weights_file: Path, tmp_path: Path,
                                capsys) -> None:
    rc = cli_main(["visualize", str(sim_data / ONLINE), "--map", str(sim_map), "--out", str(tmp_path / "cli"),
                   "--frames", "1", "--weights", str(fresh_weights_file)])
    assert rc == 0
    pngs = sorted((tmp_path / "cli").glob("*.png"))
    assert len(pngs) == 1 and cv2.imread(str(pngs[0])).shape == expected_shape(DEFAULT_DPI)
    assert pngs[0].name in capsys.readouterr().out
