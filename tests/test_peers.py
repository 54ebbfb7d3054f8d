"""The peers' continuous-time methods (bench/ct_methods.py) recover an in-class plant."""

from __future__ import annotations

import numpy as np
import pytest

from bench.ct_methods import srivc, svf_rls
from bench.peers import DT, SVF_BANDWIDTH, SVF_ORDER, record


@pytest.fixture(scope="module")
def noiseless_stiff():
    # 30 s of the demo's steps on the stiff link, no velocity noise, a 2^22-count encoder
    return record("stiff", seed=3, seconds=30.0, noiseless=True)


def test_svf_rls_recovers_b_d_q(noiseless_stiff) -> None:
    rec = noiseless_stiff
    estimate = svf_rls(rec.u_held, rec.position, DT, SVF_BANDWIDTH, SVF_ORDER)
    np.testing.assert_allclose(estimate.theta, rec.theta_true, rtol=0.01)
    assert estimate.history is not None and estimate.history.shape == (len(rec.t), 3)
    assert np.all(estimate.half_width > 0)


def test_srivc_recovers_b_d_q(noiseless_stiff) -> None:
    rec = noiseless_stiff
    estimate = srivc(rec.u_held, rec.position, DT, SVF_BANDWIDTH)
    np.testing.assert_allclose(estimate.theta, rec.theta_true, rtol=0.01)
    assert 1 <= estimate.iterations < 30  # converged before the cap
    assert np.all(estimate.half_width > 0)
