"""Per-frame records of a long run stay compact (opengs_fusion.mapping.pose_log): a pose log reads like the list
of (timestamp, camera-to-world) pairs it replaced, survives a checkpoint round trip, and costs ~104 bytes a frame."""

from __future__ import annotations

import numpy as np
import pytest

from opengs_fusion.mapping.pose_log import PoseLog, RowLog


def _poses(n: int, seed: int = 0) -> list[tuple[float, np.ndarray]]:
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        w, x, y, z = q
        R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                      [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                      [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, rng.normal(size=3)
        out.append((i / 30.0, T))
    return out


def test_a_pose_log_reads_like_the_list_of_pairs_it_replaces() -> None:
    pairs = _poses(1000)
    log = PoseLog()
    for p in pairs:
        log.append(p)
    assert len(log) == 1000
    for (t, T), (t2, T2) in zip(pairs, log, strict=True):
        assert t2 == t and np.array_equal(T2, T)  # exact: float64 rows, the last row of T is rebuilt as 0 0 0 1
    assert log[-1][0] == pairs[-1][0] and np.array_equal(log[0][1], pairs[0][1])
    np.testing.assert_array_equal(log.timestamps(), [t for t, _ in pairs])
    np.testing.assert_array_equal(log.poses(), np.stack([T for _, T in pairs]))
    again = PoseLog((t, T.tolist()) for t, T in log)  # as a checkpoint stores and reloads it
    assert [t for t, _ in again] == [t for t, _ in pairs]
    assert log.nbytes <= 1.5 * 1000 * 13 * 8 + 256 * 13 * 8  # 104 bytes a frame, plus spare capacity
    with pytest.raises(IndexError):
        log[1000]
    with pytest.raises(ValueError, match="4x4"):
        log.append((0.0, np.eye(3)))


def test_a_row_log_grows_clears_and_hands_out_copies() -> None:
    log = RowLog(3, initial=2)
    for i in range(600):
        log.append(np.full(3, i, np.float64))
    a = log.array()
    assert a.shape == (600, 3) and a[599, 0] == 599
    a[0] = -1
    assert log.row(0)[0] == 0  # the log's rows are not the caller's
    flags = RowLog(0, bool)
    flags.append(True)
    flags.append(False)
    assert flags.array().tolist() == [True, False]
    log.clear()
    assert len(log) == 0 and log.array().shape == (0, 3)
