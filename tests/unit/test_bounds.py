"""Static CRLB and tracking PCRB (SPEC §1), against hand-computed cases."""

import numpy as np
import pytest
from cofuse.shared.bounds import (
    fisher_information,
    pcrb_position_rms,
    posterior_crb,
    static_crlb,
)
from cofuse.shared.ekf import RssMeasurementModel
from cofuse.shared.pathloss import PAPER_LOG, LogDistance

MODEL = LogDistance(A=-40.0, n=2.0, sigma=2.0)


def test_fisher_information_of_a_symmetric_cross():
    # Node at the origin, RNs at distance 2 on both axes: each gradient has magnitude
    # c = 10 n / (ln 10 · d) along its axis, so J = 2 c² / σ² · I.
    rn = np.array([[2.0, 0.0], [-2.0, 0.0], [0.0, 2.0], [0.0, -2.0]])
    c = 10 * 2.0 / (np.log(10) * 2.0)
    J = fisher_information(np.zeros((1, 2)), rn, MODEL)
    np.testing.assert_allclose(J, 2 * c**2 / 4.0 * np.eye(2), rtol=1e-13)
    np.testing.assert_allclose(static_crlb(np.zeros((1, 2)), rn, MODEL), np.linalg.inv(J), rtol=1e-13)
    # Masking the y-axis RNs leaves no information along y.
    mask = np.array([[True, True, False, False]])
    with pytest.raises(ValueError, match="singular"):
        static_crlb(np.zeros((1, 2)), rn, MODEL, mask)
    assert fisher_information(np.zeros((1, 2)), rn, MODEL, mask)[1, 1] == 0.0


def test_second_node_adds_its_information():
    rn = np.array([[0.0, 0.0], [0.0, 5.0], [8.0, 0.0], [8.0, 5.0]])
    host = np.array([3.0, 3.0])
    second = host + [0.0, -0.5]
    both = fisher_information(np.array([host, second]), rn, PAPER_LOG)
    single = fisher_information(host[None], rn, PAPER_LOG) + fisher_information(second[None], rn, PAPER_LOG)
    np.testing.assert_allclose(both, single, rtol=1e-13)
    # …and it equals Hᵀ R⁻¹ H of the EKF's own Jacobian.
    model = RssMeasurementModel(rn, PAPER_LOG)
    H = model.jacobian(np.r_[host, 0, 0], np.array([[0.0, 0.0], [0.0, -0.5]]))[:, :2]
    np.testing.assert_allclose(both, H.T @ H / PAPER_LOG.sigma**2, rtol=1e-13)
    assert np.trace(static_crlb(np.array([host, second]), rn, PAPER_LOG)) < np.trace(
        static_crlb(host[None], rn, PAPER_LOG))


def test_pcrb_one_step_against_tichavsky_by_hand():
    rn = np.array([[0.0, 0.0], [4.0, 0.0], [0.0, 3.0]])
    q, T = 0.1, 0.5
    P0 = np.diag([1.0, 2.0, 0.25, 0.5])
    x1 = np.array([1.2, 1.1])
    F = np.array([[1, 0, T, 0], [0, 1, 0, T], [0, 0, 1, 0], [0, 0, 0, 1.0]])
    Q = q * np.array([
        [T**3 / 3, 0, T**2 / 2, 0],
        [0, T**3 / 3, 0, T**2 / 2],
        [T**2 / 2, 0, T, 0],
        [0, T**2 / 2, 0, T],
    ])
    Qi = np.linalg.inv(Q)
    D11 = F.T @ Qi @ F
    D12 = -F.T @ Qi
    D21 = D12.T
    deltas = x1 - rn
    H = np.zeros((3, 4))
    H[:, :2] = -(20.0 / np.log(10.0)) * deltas / np.sum(deltas**2, axis=1)[:, None]
    D22 = Qi + H.T @ H / 4.0
    J0 = np.linalg.inv(P0)
    J1 = D22 - D21 @ np.linalg.inv(J0 + D11) @ D12
    bound = posterior_crb(x1[None], np.zeros((1, 1, 2)), np.array([T]), q, P0, rn, MODEL)
    assert bound.shape == (1, 4, 4)
    np.testing.assert_allclose(bound[0], np.linalg.inv(J1), rtol=1e-10, atol=1e-12)
    assert pcrb_position_rms(bound) == pytest.approx(np.sqrt(np.trace(np.linalg.inv(J1)[:2, :2])))


def test_pcrb_limits():
    rn = np.array([[0.0, 0.0], [0.0, 5.0], [8.0, 0.0], [8.0, 5.0]])
    steps = 20
    host = np.column_stack([np.linspace(1, 7, steps), np.full(steps, 3.0)])
    offsets = np.zeros((steps, 1, 2))
    P0 = np.diag([4.0, 4.0, 1.0, 1.0])
    # Enormous q: the past says nothing, so each epoch's bound is the static CRLB.
    loose = posterior_crb(host, offsets, np.full(steps, 1.0), 1e9, P0, rn, PAPER_LOG)
    static = static_crlb(host[:, None, :], rn, PAPER_LOG)
    np.testing.assert_allclose(loose[:, :2, :2], static, rtol=1e-4)
    # Ordinary q: memory makes the bound tighter than the static one, and it tightens over time.
    tracked = posterior_crb(host, offsets, np.full(steps, 0.1), 0.05, P0, rn, PAPER_LOG)
    traces = np.trace(tracked[:, :2, :2], axis1=1, axis2=2)
    assert np.all(traces < np.trace(static, axis1=1, axis2=2))
    assert traces[-1] < 0.5 * traces[0]
    # An epoch with no readings is a pure prediction, and T = 0 on it changes nothing.
    mask = np.ones((steps, 1, 4), dtype=bool)
    mask[5] = False
    T_steps = np.full(steps, 0.1)
    T_steps[5] = 0.0
    gap = posterior_crb(host, offsets, T_steps, 0.05, P0, rn, PAPER_LOG, mask)
    np.testing.assert_allclose(gap[5], gap[4], rtol=1e-12)
    assert np.all(np.isfinite(gap))


def test_pcrb_rejects_bad_shapes():
    with pytest.raises(ValueError, match="P0"):
        posterior_crb(np.zeros((3, 2)), np.zeros((3, 1, 2)), np.ones(3), 0.05, np.eye(6),
                      np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]), PAPER_LOG)
    with pytest.raises(ValueError, match="T_steps"):
        posterior_crb(np.zeros((3, 2)), np.zeros((3, 1, 2)), -np.ones(3), 0.05, np.eye(4),
                      np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]), PAPER_LOG)
