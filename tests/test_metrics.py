"""Table 1 metrics against hand-computed values."""

from __future__ import annotations

import numpy as np

from da4ad.core.metrics import accuracy_row, body_frame_errors, markdown_table, wrap_angle


def test_body_frame_split_is_longitudinal_and_lateral():
    truth = np.array([[0.0, 0.0, np.pi / 2], [10.0, 5.0, 0.0]])
    est = np.array([[0.0, 0.3, np.pi / 2 + 0.01], [10.0, 4.9, -0.02]])
    e = body_frame_errors(est, truth)
    # Heading north: a +y error is longitudinal (ahead). Heading east: -y error is lateral (right).
    np.testing.assert_allclose(e[0], [0.3, 0.0, 0.01], atol=1e-12)
    np.testing.assert_allclose(e[1], [0.0, -0.1, -0.02], atol=1e-12)


def test_yaw_wraps_across_pi():
    e = body_frame_errors(np.array([[0, 0, np.pi - 0.01]]), np.array([[0, 0, -np.pi + 0.01]]))
    assert abs(e[0, 2] + 0.02) < 1e-12
    assert wrap_angle(np.array([3 * np.pi]))[0] == -np.pi


def test_row_figures_and_na():
    truth = np.zeros((4, 3))
    est = np.array([[0.05, 0, 0], [0, 0.15, np.radians(0.2)], [0.25, 0, np.radians(-0.5)], [9, 9, 1]])
    row = accuracy_row(est, truth, np.array([True, True, True, False]))
    assert row.na_pct == 25.0
    assert np.isclose(row.horizontal_rms, np.sqrt((0.05**2 + 0.15**2 + 0.25**2) / 3))
    assert np.isclose(row.horizontal_max, 0.25)
    assert np.isclose(row.under_0_1m_pct, 100 / 3) and np.isclose(row.under_0_2m_pct, 200 / 3)
    assert row.under_0_3m_pct == 100.0
    assert np.isclose(row.yaw_max_deg, 0.5) and np.isclose(row.under_0_3deg_pct, 200 / 3)
    assert np.isclose(row.lateral_max, 0.15) and np.isclose(row.longitudinal_max, 0.25)
    table = markdown_table({"DA4AD": row})
    assert table.splitlines()[2].startswith("| DA4AD | 4 | 25.0 |")


def test_all_unavailable_gives_nan_errors_not_a_crash():
    row = accuracy_row(np.zeros((3, 3)), np.zeros((3, 3)), np.zeros(3, bool))
    assert row.na_pct == 100.0 and np.isnan(row.horizontal_rms)
