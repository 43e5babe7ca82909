"""The ESKF's replay of a fixed simulated drive equals the recorded reference
(tests/fusion/data/replay_reference.npz, written by tests/fusion/replay_reference.py before the
filter's speed work): states, covariances and update results to 1e-12."""

from __future__ import annotations

import numpy as np
import pytest

from replay_reference import CASES, DATA, run_case

TOL = 1e-12


@pytest.mark.parametrize("case", CASES)
def test_replay_equals_reference(case: str) -> None:
    ref = np.load(DATA)
    got = run_case(case)
    for key in ("t", "status", "u_kind", "u_stamp", "u_outcome", "u_dof"):
        np.testing.assert_array_equal(got[key], ref[f"{case}/{key}"], err_msg=key)
    np.testing.assert_allclose(got["state"], ref[f"{case}/state"], rtol=TOL, atol=TOL)
    np.testing.assert_allclose(got["u_nis"], ref[f"{case}/u_nis"], rtol=1e-10, atol=TOL)
    np.testing.assert_allclose(got["u_innovation"], ref[f"{case}/u_innovation"], rtol=1e-10,
                               atol=TOL)
    cov, want = got["cov"], ref[f"{case}/cov"]
    n = int(round((np.sqrt(8 * cov.shape[1] + 1) - 1) / 2))
    iu = np.triu_indices(n)
    diag = want[:, iu[0] == iu[1]]  # the variances, in triangle order of the diagonal
    scale = np.sqrt(diag[:, iu[0]] * diag[:, iu[1]])  # sqrt(Pii Pjj) per entry
    assert np.all(np.abs(cov - want) <= TOL * scale + 1e-300), \
        f"covariance differs by {np.max(np.abs(cov - want) / scale):.2e} of sqrt(Pii Pjj)"
