"""feed_dataset's batched feed gives the estimator the IMU batches and measurements in the order of
the full arrival-order merge (ties: IMU first), unsorted and tied stamps included."""

import heapq
from types import SimpleNamespace

import numpy as np
import pytest

from da4ad.fusion.dataset import Dataset, feed_dataset
from da4ad.io.records import ImuSample


class _Recorder:
    def __init__(self) -> None:
        self.calls: list[tuple] = []

    def feed_imu_batch(self, t, w, a, rx=None) -> None:
        self.calls.append(("imu", tuple(np.asarray(t).tolist()), np.asarray(w).tobytes(),
                           np.asarray(a).tobytes(), None if rx is None else tuple(rx.tolist())))

    def feed_visual(self, m) -> None:
        self.calls.append(("measurement", m.tag))

    feed_gnss = feed_visual  # (the stand-in measurements all arrive here: their tag tells)

    def flush(self) -> None:
        self.calls.append(("flush",))


def _merged(ds: Dataset) -> list[tuple]:
    """The reference: walk the full merge, IMU samples between two measurements as one batch."""
    rec = _Recorder()
    streams = [((s.stamp_ns, 0, i, s) for i, s in enumerate(ds.imu)),
               ((m.stamp_ns + ds.visual_delay_ns, 1, i, m) for i, m in enumerate(ds.visual)),
               ((g.stamp_ns + ds.gnss_delay_ns, 2, i, g) for i, g in enumerate(ds.gnss))]
    batch: list[int] = []

    def push() -> None:
        if batch:
            s = [ds.imu[i] for i in batch]
            rx = [x.receive_ns for x in s]
            rec.feed_imu_batch(np.array([x.stamp_ns for x in s], dtype=np.int64),
                               np.array([x.angular_velocity for x in s], dtype=float),
                               np.array([x.linear_acceleration for x in s], dtype=float),
                               None if None in rx else np.array(rx, dtype=np.int64))
            batch.clear()
    for _, kind, i, item in heapq.merge(*streams, key=lambda e: (e[0], e[1], e[2])):
        if kind == 0:
            assert not batch or batch[-1] == i - 1
            batch.append(i)
        else:
            push()
            (rec.feed_visual if kind == 1 else rec.feed_gnss)(item)
    push()
    rec.flush()
    return rec.calls


@pytest.mark.parametrize("seed", range(12))
def test_batched_feed_follows_the_merge(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = int(rng.integers(0, 80))
    t = np.cumsum(rng.integers(0, 4, size=n)) * 5  # ties and repeats
    if seed % 3 == 0 and n > 5:  # out of order stamps (a driver's clock stepping back)
        t[n // 2:] -= 40
    imu = [ImuSample(int(s), rng.normal(size=3), rng.normal(size=3),
                     receive_ns=None if seed % 4 == 1 else int(s) + 2) for s in t]

    def meas(k: int, kind: str) -> list[SimpleNamespace]:
        st = np.sort(rng.integers(-10, int(t.max() if n else 10) + 20, size=k)) * 1
        if seed % 2 and k > 3:
            st[1], st[2] = st[2], st[1]  # out of order measurements too
        return [SimpleNamespace(stamp_ns=int(s), tag=(kind, j)) for j, s in enumerate(st)]
    ds = Dataset(imu, meas(int(rng.integers(0, 15)), "visual"), None,
                 gnss=meas(int(rng.integers(0, 6)), "gnss"),
                 visual_delay_ns=int(rng.integers(0, 3)) * 5, gnss_delay_ns=5 * (seed % 2))
    rec = _Recorder()
    feed_dataset(rec, ds)  # type: ignore[arg-type]
    assert rec.calls == _merged(ds)
