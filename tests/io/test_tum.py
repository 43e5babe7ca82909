"""TUM trajectory files: exact stamps, read back by us and by evo."""

from __future__ import annotations

import numpy as np
import pytest
from evo.tools.file_interface import read_tum_trajectory_file
from scipy.spatial.transform import Rotation

from da4ad.io.errors import LogError
from da4ad.io.tum import read_tum
from da4ad.io.records import PoseStamped
from da4ad.io.writer import TumWriter, format_tum_line


def poses(n: int, t0: int) -> list[PoseStamped]:
    rng = np.random.default_rng(7)
    qs = Rotation.from_euler("zyx", rng.normal(0, 0.5, (n, 3))).as_quat()
    return [PoseStamped(t0 + i * 100_000_007, rng.normal(0, 100, 3), qs[i]) for i in range(n)]


def test_line_format_is_exact() -> None:
    line = format_tum_line(1_700_000_000_000_000_001, np.array([1.0, -2.5, 3.0]),
                           np.array([0.0, 0.0, 0.0, 1.0]))
    assert line == ("1700000000.000000001 1.000000000 -2.500000000 3.000000000 "
                    "0.000000000 0.000000000 0.000000000 1.000000000\n")


def test_tum_round_trip_ours_and_evo(tmp_path) -> None:
    path = tmp_path / "fused.tum"
    track = poses(40, 1_700_000_000_123_456_789)
    with TumWriter(path) as w:
        for p in track:
            w.write_pose(p)
        assert w.partial_path.exists() and not path.exists()  # temp name until closed
        # flushed per line: the partial file already holds every line
        assert len(w.partial_path.read_text().splitlines()) == 40
    assert path.exists() and not w.partial_path.exists()

    stamps, pos, quat = read_tum(path)
    assert stamps.tolist() == [p.stamp_ns for p in track]  # exact ns through the text
    np.testing.assert_allclose(pos, [p.position for p in track], rtol=0, atol=5e-10)
    np.testing.assert_allclose(quat, [p.orientation for p in track], rtol=0, atol=5e-10)

    traj = read_tum_trajectory_file(str(path))
    assert traj.num_poses == 40
    np.testing.assert_allclose(traj.timestamps, [p.stamp_ns / 1e9 for p in track], rtol=0,
                               atol=1e-6)
    np.testing.assert_allclose(traj.positions_xyz, pos, rtol=0, atol=1e-12)
    # evo stores quaternions w, x, y, z
    np.testing.assert_allclose(traj.orientations_quat_wxyz[:, [1, 2, 3, 0]], quat, atol=1e-12)


def test_tum_writer_renames_on_interrupt(tmp_path) -> None:
    path = tmp_path / "cut.tum"
    with pytest.raises(KeyboardInterrupt):
        with TumWriter(path) as w:
            for p in poses(5, 10**9):
                w.write_pose(p)
            raise KeyboardInterrupt
    assert len(read_tum(path)[0]) == 5


def test_read_tum_rejects_bad_lines(tmp_path) -> None:
    path = tmp_path / "bad.tum"
    path.write_text("# comment\n1.0 0 0 0 0 0 0 1\n2.0 0 0\n")
    with pytest.raises(LogError, match=r"bad\.tum:3: expected 8 columns"):
        read_tum(path)
