"""Shared fixtures for the log layer tests: tiny deterministic records and a log holding every
record type, plus independent (mcap-library) helpers to count what a file holds."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from mcap.data_stream import ReadDataStream
from mcap.reader import make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import breakup_chunk
from scipy.spatial.transform import Rotation

from da4ad.io.geodesy import Datum
from da4ad.io.records import (CameraFrame, CameraInfo, GnssFix, ImuSample, LidarScan,
                              PoseStamped, StaticTransform)
from da4ad.io.writer import LogWriter

DATUM = Datum(37.4219, -122.0841, 12.5)
T0 = 1_700_000_000_123_456_789  # a realistic epoch stamp, ns

TOPIC_IMU = "/imu/data"
TOPIC_IMAGE = "/camera/front/image/compressed"
TOPIC_INFO = "/camera/front/camera_info"
TOPIC_LIDAR = "/lidar/points"
TOPIC_GNSS = "/gnss/fix"
TOPIC_GT = "/ground_truth/odometry"
TOPIC_POSE = "/da4ad/pose"
TOPIC_DIAG = "/diagnostics"


def camera_info(name: str = "front") -> CameraInfo:
    """A 64x32 pinhole camera looking forward, mounted 1.5 m ahead, 1.2 m up."""
    K = np.array([[40.0, 0.0, 31.5], [0.0, 40.0, 15.5], [0.0, 0.0, 1.0]])
    T = np.eye(4)
    # optical axes in the body (FLU): x_cam = -y_body, y_cam = -z_body, z_cam = x_body
    T[:3, :3] = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    T[:3, 3] = [1.5, 0.0, 1.2]
    return CameraInfo(name, 64, 32, K, T, np.array([0.01, -0.002, 0.0, 0.0, 0.0005]))


def smooth_image(seed: int, h: int = 32, w: int = 64) -> np.ndarray:
    """An (h, w, 3) uint8 RGB image of smooth gradients (JPEG-friendly), seeded."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w].astype(float)
    a, b, c = rng.uniform(0.5, 3.0, 3)
    img = np.stack([128 + 100 * np.sin(xx / (7 * a)), 128 + 100 * np.cos(yy / (5 * b)),
                    128 + 90 * np.sin((xx + yy) / (9 * c))], axis=2)
    return np.clip(img, 0, 255).astype(np.uint8)


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(float) - b.astype(float)) ** 2)
    return float("inf") if mse == 0 else 10 * np.log10(255.0**2 / mse)


@dataclass
class WrittenLog:
    """A log with every record type and the records that went in, by topic, in write order."""

    path: Path
    records: dict[str, list]
    info: CameraInfo
    extra_static: StaticTransform
    gyro_var: float = 2.5e-7
    accel_var: float = 4.0e-4


def write_full_log(path: Path, seed: int = 0, n_imu: int = 50) -> WrittenLog:
    """IMU at 200 Hz, GT at 100 Hz, images + camera info at 10 Hz, LiDAR at 10 Hz, GNSS at 5 Hz,
    plus poses, diagnostics and static transforms; all interleaved in time order."""
    rng = np.random.default_rng(seed)
    info = camera_info()
    lidar_tf = np.eye(4)
    lidar_tf[:3, :3] = Rotation.from_euler("z", 0.02).as_matrix()
    lidar_tf[:3, 3] = [0.3, 0.0, 1.8]
    extra = StaticTransform("base_link", "lidar", lidar_tf, T0)
    recs: dict[str, list] = {t: [] for t in (TOPIC_IMU, TOPIC_IMAGE, TOPIC_INFO, TOPIC_LIDAR,
                                             TOPIC_GNSS, TOPIC_GT, TOPIC_POSE, TOPIC_DIAG)}
    events: list[tuple[int, int, str, object]] = []
    for i in range(n_imu):
        t = T0 + i * 5_000_000
        events.append((t, 0, TOPIC_IMU, ImuSample(t, rng.normal(0, 0.1, 3),
                                                  np.array([0, 0, 9.81]) + rng.normal(0, .2, 3))))
        if i % 2 == 0:
            q = Rotation.from_euler("zyx", rng.normal(0, 0.3, 3)).as_quat()
            cov = np.diag(rng.uniform(1e-4, 1e-2, 6))
            events.append((t, 1, TOPIC_GT, PoseStamped(
                t, rng.normal(0, 50, 3), q, "map", "base_link", rng.normal(0, 5, 3),
                rng.normal(0, 0.2, 3), cov)))
        if i % 20 == 0:
            frame = CameraFrame(t, "front", smooth_image(seed * 1000 + i), info)
            events.append((t, 2, TOPIC_INFO, info))
            events.append((t, 3, TOPIC_IMAGE, frame))
            pts = rng.normal(0, 10, (100, 3)).astype(np.float32)
            events.append((t, 4, TOPIC_LIDAR, LidarScan(
                t, pts, rng.uniform(0, 1, 100).astype(np.float32),
                (np.arange(100) % 32).astype(np.uint16))))
            q = Rotation.from_euler("z", rng.uniform(-3, 3)).as_quat()
            events.append((t, 5, TOPIC_POSE, PoseStamped(t, rng.normal(0, 50, 3), q,
                                                         covariance=np.diag([.01, .02, .03,
                                                                             .04, .05, .06]))))
            events.append((t, 6, TOPIC_DIAG, (t, "eskf", int(i // 20) % 4, f"epoch {i}",
                                              {"nis": f"{rng.uniform(0, 10):.3f}"})))
        if i % 40 == 0:
            events.append((t, 7, TOPIC_GNSS, GnssFix(
                t, rng.normal(0, 30, 3), np.diag([0.25, 0.25, 1.0]), status=0)))
    events.sort(key=lambda e: (e[0], e[1]))
    gv, av = 2.5e-7, 4.0e-4
    with LogWriter(path, datum=DATUM.as_tuple()) as w:
        w.write_tf_static([extra], stamp_ns=T0)
        w.write_metadata("da4ad.trial", {"name": "test", "seed": str(seed)})
        for t, _k, topic, rec in events:
            recs[topic].append(rec)
            if topic == TOPIC_IMU:
                w.write_imu(topic, rec, gv, av)
            elif topic == TOPIC_GT:
                w.write_odometry(topic, rec)
            elif topic == TOPIC_INFO:
                w.write_camera_info(topic, rec, t)
            elif topic == TOPIC_IMAGE:
                w.write_image(topic, rec, jpeg_quality=95)
            elif topic == TOPIC_LIDAR:
                w.write_lidar(topic, rec)
            elif topic == TOPIC_POSE:
                w.write_pose_with_covariance(topic, rec)
            elif topic == TOPIC_DIAG:
                w.write_diagnostics(topic, *rec)
            elif topic == TOPIC_GNSS:
                w.write_gnss(topic, rec)
    return WrittenLog(Path(path), recs, info, extra, gv, av)


@pytest.fixture
def full_log(tmp_path: Path) -> WrittenLog:
    return write_full_log(tmp_path / "full.mcap")


def write_imu_log(path: Path, n: int, chunk_size: int = 4096, compression: str = "zstd",
                  seed: int = 0) -> list[ImuSample]:
    """n IMU samples at 200 Hz in many small chunks (for the fault tests)."""
    rng = np.random.default_rng(seed)
    samples = [ImuSample(T0 + i * 5_000_000, rng.normal(0, 0.1, 3), rng.normal(0, 1, 3))
               for i in range(n)]
    with LogWriter(path, chunk_size=chunk_size, compression=compression) as w:
        for s in samples:
            w.write_imu(TOPIC_IMU, s, 1e-6, 1e-4)
    return samples


def chunk_table(path: Path) -> list[tuple[int, int, int]]:
    """(chunk start offset, chunk record length, message count) of every chunk, in file order,
    read with the mcap library alone (independent of our reader)."""
    out = []
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
        assert summary is not None
        for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
            f.seek(ci.chunk_start_offset + 9)
            chunk = Chunk.read(ReadDataStream(f))
            n = sum(isinstance(r, Message) for r in breakup_chunk(chunk, validate_crc=True))
            out.append((ci.chunk_start_offset, ci.chunk_length, n))
    return out


@pytest.fixture
def h():
    """This module's helpers: the importlib import mode cannot import a conftest by name."""
    import sys
    return sys.modules[__name__]
