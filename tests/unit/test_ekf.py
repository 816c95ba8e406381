"""The cooperative EKF: measurement model, motion model, both engines and their agreement."""

import numpy as np
import pytest
from cofuse.shared.ekf import (
    BatchedEngine,
    FilterpyEngine,
    FilterSettings,
    RobustUpdate,
    RssMeasurementModel,
    State2D,
    State3D,
    constant_velocity,
    initial_state,
    position_slice,
    velocity_slice,
)
from cofuse.shared.geometry import world_offsets
from cofuse.shared.pathloss import PAPER_IEEE, PAPER_LOG, LogDistance
from filterpy.common import Q_continuous_white_noise
from scipy.stats import chi2

ENGINES = [FilterpyEngine, BatchedEngine]
RN_2D = np.array([(0, 0), (0, 5), (8, 0), (8, 5), (16, 0), (16, 5)], dtype=float)
RN_3D = np.array([(x, y, z) for x in (0, 8) for y in (0, 8) for z in (0, 8)], dtype=float)
BODY = {2: np.array([[0.0, 0.0], [0.0, -0.5]]), 3: np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.5]])}


def _rn(D):
    return RN_2D if D == 2 else RN_3D


def _start(D, K, rng):
    centre = np.array([5.0, 2.5] if D == 2 else [4.0, 4.0, 4.0])
    x0 = np.concatenate([centre + rng.normal(0, 1.0, (K, D)), rng.normal(0, 0.3, (K, D))], axis=1)
    P0 = np.broadcast_to(np.diag([2.0] * D + [0.5] * D), (K, 2 * D, 2 * D)).copy()
    P0[:, 0, 1] = P0[:, 1, 0] = 0.3  # a correlated prior exercises every term of the update
    return x0, P0


def test_state_layout():
    assert [int(s) for s in State2D] == [0, 1, 2, 3]
    assert State3D.VZ == 5 and State3D.Z == 2
    assert position_slice(3) == slice(0, 3) and velocity_slice(2) == slice(2, 4)


@pytest.mark.parametrize("D", [2, 3])
def test_constant_velocity_matches_filterpy_and_vectorises(D):
    F, Q = constant_velocity(D, 0.3, 0.05)
    expected_Q = Q_continuous_white_noise(dim=2, dt=0.3, spectral_density=0.05, block_size=D, order_by_dim=False)
    np.testing.assert_allclose(Q, expected_Q, rtol=1e-15, atol=1e-18)
    assert F[0, D] == 0.3 and F[D, D] == 1.0 and F[D, 0] == 0.0
    T = np.array([0.0, 0.1, 0.3])
    Fs, Qs = constant_velocity(D, T, 0.05)
    assert Fs.shape == (3, 2 * D, 2 * D)
    np.testing.assert_array_equal(Fs[0], np.eye(2 * D))
    np.testing.assert_array_equal(Qs[0], 0.0)
    np.testing.assert_allclose(Qs[2], Q, rtol=1e-15)


@pytest.mark.parametrize("D", [2, 3])
@pytest.mark.parametrize("path_loss", [PAPER_LOG, PAPER_IEEE], ids=["log", "ieee"])
def test_jacobian_matches_finite_differences(D, path_loss):
    rng = np.random.default_rng(D)
    model = RssMeasurementModel(_rn(D), path_loss)
    attitude = np.array([0.2, -0.1, 0.7])
    offsets = world_offsets(BODY[D], attitude)
    for _ in range(5):
        x = np.concatenate([rng.uniform(0.5, 7.5, D), rng.normal(0, 1, D)])
        H = model.jacobian(x, offsets)
        assert H.shape == (2 * len(_rn(D)), 2 * D)
        eps = 1e-6
        numeric = np.empty_like(H)
        for s in range(2 * D):
            step = np.zeros(2 * D)
            step[s] = eps
            numeric[:, s] = (model.h(x + step, offsets) - model.h(x - step, offsets)) / (2 * eps)
        np.testing.assert_allclose(H, numeric, rtol=1e-6, atol=1e-8)
        assert np.all(H[:, D:] == 0.0)


def test_jacobian_is_the_closed_form_log_expression():
    model = RssMeasurementModel(RN_2D, PAPER_LOG)
    offsets = np.array([[0.0, 0.0], [0.3, -0.4]])
    x = np.array([3.0, 1.0, 0.0, 0.0])
    H = model.jacobian(x, offsets)
    for i in range(2):
        for j, X in enumerate(RN_2D):
            delta = x[:2] + offsets[i] - X
            expected = -(10 * PAPER_LOG.n / np.log(10)) * delta / (delta @ delta)
            np.testing.assert_allclose(H[i * len(RN_2D) + j, :2], expected, rtol=1e-13)


def test_distance_guard_in_h_and_H():
    model = RssMeasurementModel(RN_2D, PAPER_LOG)
    on_top = np.array([1e-9, 0.0, 0.0, 0.0])  # host 1 nm from RN 0
    h = model.h(on_top, np.zeros((1, 2)), d_min=0.1)
    H = model.jacobian(on_top, np.zeros((1, 2)), d_min=0.1)
    assert h[0] == pytest.approx(PAPER_LOG.mean_rss(0.1))
    assert np.all(H[0] == 0.0) and np.all(np.isfinite(H)) and np.all(np.isfinite(h))


def _hand_update(x, P, z, H, h, R):
    """Textbook EKF update with the Joseph form, for reference."""
    S = H @ P @ H.T + R
    K = P @ H.T @ np.linalg.inv(S)
    nu = z - h
    I_KH = np.eye(len(x)) - K @ H
    return x + K @ nu, I_KH @ P @ I_KH.T + K @ R @ K.T, nu @ np.linalg.solve(S, nu)


@pytest.mark.parametrize("engine_type", ENGINES)
def test_one_step_against_hand_computed_matrices(engine_type):
    # D = 2, one node, three RNs, T = 0.5 s, q = 0.1, the log model A = −40, n = 2, σ = 2.
    rn = np.array([[0.0, 0.0], [4.0, 0.0], [0.0, 3.0]])
    path_loss = LogDistance(A=-40.0, n=2.0, sigma=2.0)
    settings = FilterSettings(D=2, q=0.1)
    x0 = np.array([1.0, 1.0, 0.4, 0.2])
    P0 = np.diag([1.0, 1.0, 0.25, 0.25])
    T = 0.5
    F = np.array([[1, 0, T, 0], [0, 1, 0, T], [0, 0, 1, 0], [0, 0, 0, 1.0]])
    Q = 0.1 * np.array([
        [T**3 / 3, 0, T**2 / 2, 0],
        [0, T**3 / 3, 0, T**2 / 2],
        [T**2 / 2, 0, T, 0],
        [0, T**2 / 2, 0, T],
    ])
    x_prior = F @ x0  # (1.2, 1.1, 0.4, 0.2)
    P_prior = F @ P0 @ F.T + Q
    # h_j = −40 − 20 log10 d_j, ∂h_j/∂x = −(20/ln 10)(x − X_j)/d_j² at the prior (1.2, 1.1).
    deltas = x_prior[:2] - rn
    d2 = np.sum(deltas**2, axis=1)
    h = -40.0 - 10.0 * np.log10(d2)
    H = np.zeros((3, 4))
    H[:, :2] = -(20.0 / np.log(10.0)) * deltas / d2[:, None]
    R = 4.0 * np.eye(3)
    z = np.array([-44.0, -51.0, -47.5])
    x_post, P_post, nis = _hand_update(x_prior, P_prior, z, H, h, R)
    np.testing.assert_allclose(x_prior, [1.2, 1.1, 0.4, 0.2])

    engine = engine_type(settings, RssMeasurementModel(rn, path_loss), x0[None], P0[None])
    engine.predict(np.array([T]))
    np.testing.assert_allclose(engine.x[0], x_prior, rtol=1e-14)
    np.testing.assert_allclose(engine.P[0], P_prior, rtol=1e-14)
    report = engine.update(z[None], np.zeros((1, 1, 2)))
    np.testing.assert_allclose(engine.x[0], x_post, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(engine.P[0], P_post, rtol=1e-12, atol=1e-12)
    assert report.used[0] == 3 and report.rejected[0] == 0
    assert report.nis[0] == pytest.approx(nis, rel=1e-10)


def _agreement_inputs(D, K, steps, rng, model):
    """Readings from a drifting truth with missing values, inf, outliers and silent epochs."""
    M = 2
    N = len(_rn(D))
    truth = np.concatenate([np.full(D, 2.0) + rng.normal(0, 0.2, D), np.full(D, 0.2)])
    for _ in range(steps):
        T = rng.choice([0.0, 0.05, 0.1, 0.37], size=K)
        attitude = np.column_stack([rng.normal(0, 0.1, K), rng.normal(0, 0.1, K), rng.uniform(-np.pi, np.pi, K)])
        offsets = world_offsets(BODY[D], attitude)
        truth = truth + np.concatenate([truth[D:] * 0.1, np.zeros(D)])
        z = model.h(np.broadcast_to(truth, (K, 2 * D)), offsets) + rng.normal(0, 3.0, (K, M * N))
        z -= np.where(rng.random(z.shape) < 0.15, rng.normal(12.0, 4.0, z.shape), 0.0)  # NLOS
        z[rng.random(z.shape) < 0.2] = np.nan
        z[rng.random(z.shape) < 0.02] = np.inf
        z[rng.random(K) < 0.1] = np.nan  # a whole formation hears nothing
        yield T, z, offsets


def _drss_model(D, path_loss):
    rn = _rn(D)
    reference = path_loss.mean_rss(np.linalg.norm(rn - rn[1], axis=1)) + 1.5
    return RssMeasurementModel(rn, path_loss, None, 1, reference_rss=reference, reference_variance=2.0)


@pytest.mark.parametrize("D", [2, 3])
@pytest.mark.parametrize("kind", ["none", "huber", "gate"])
@pytest.mark.parametrize("drss", [False, True], ids=["absolute", "drss"])
def test_engines_agree_over_many_steps(D, kind, drss):
    rng = np.random.default_rng(100 + D)
    K, steps = 6, 40
    path_loss = PAPER_LOG if D == 2 else PAPER_IEEE
    model = _drss_model(D, path_loss) if drss else RssMeasurementModel(_rn(D), path_loss)
    settings = FilterSettings(D=D, q=0.2, robust=RobustUpdate(kind=kind, huber_k=1.2, iterations=3))
    x0, P0 = _start(D, K, rng)
    reference = FilterpyEngine(settings, model, x0, P0)
    batched = BatchedEngine(settings, model, x0, P0)
    totals = np.zeros(2, dtype=int)
    for T, z, offsets in _agreement_inputs(D, K, steps, rng, RssMeasurementModel(_rn(D), path_loss)):
        for engine in (reference, batched):
            engine.predict(T)
        expected = reference.update(z, offsets)
        got = batched.update(z, offsets)
        np.testing.assert_allclose(batched.x, reference.x, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(batched.P, reference.P, rtol=1e-9, atol=1e-9)
        np.testing.assert_array_equal(got.used, expected.used)
        np.testing.assert_array_equal(got.rejected, expected.rejected)
        np.testing.assert_allclose(got.nis, expected.nis, rtol=1e-8, atol=1e-9)
        totals += [expected.used.sum(), expected.rejected.sum()]
    assert totals[0] > steps * K * 5  # the case really fused readings …
    assert (totals[1] > 0) == (kind == "gate")  # … and the gate really rejected some


@pytest.fixture(params=ENGINES, ids=lambda e: e.__name__)
def engine_type(request):
    return request.param


@pytest.mark.parametrize("kind", ["none", "huber", "gate"])
def test_every_engine_tracks_a_walk(engine_type, kind):
    """Stone Soup style: the same case over every engine variant; each must track the truth."""
    rng = np.random.default_rng(7)
    model = RssMeasurementModel(RN_2D, PAPER_LOG)
    settings = FilterSettings(D=2, q=0.05, robust=RobustUpdate(kind=kind))
    K = 4
    truth = np.array([1.0, 2.5, 0.5, 0.0])
    x0 = np.broadcast_to(truth + [1.0, -0.8, -0.3, 0.2], (K, 4)).copy()
    P0 = np.broadcast_to(np.diag([2.0, 2.0, 0.5, 0.5]), (K, 4, 4)).copy()
    engine = engine_type(settings, model, x0, P0)
    offsets = np.broadcast_to(BODY[2], (K, 2, 2))
    errors, nis, used = [], [], 0
    for _ in range(200):
        truth = truth + [0.05, 0.0, 0.0, 0.0]
        z = model.h(np.broadcast_to(truth, (K, 4)), offsets) + rng.normal(0, PAPER_LOG.sigma, (K, 12))
        engine.predict(np.full(K, 0.1))
        report = engine.update(z, offsets)
        errors.append(np.linalg.norm(engine.x[:, :2] - truth[:2], axis=1))
        nis.append(report.nis)
        used += report.used.sum()
    errors = np.array(errors)
    assert np.sqrt(np.mean(errors[50:] ** 2)) < 0.6
    assert np.all(errors[-1] < 1.0)
    # NIS of a consistent filter averages its degrees of freedom (12 readings per epoch).
    if kind == "none":
        assert 9.0 < np.mean(nis[50:]) < 15.0
    assert used > 0.95 * 200 * K * 12


@pytest.mark.parametrize("D", [2, 3])
def test_missing_reading_equals_removing_its_row(engine_type, D):
    rng = np.random.default_rng(11)
    model = RssMeasurementModel(_rn(D), PAPER_LOG)
    settings = FilterSettings(D=D)
    x0, P0 = _start(D, 1, rng)
    offsets = world_offsets(BODY[D], np.array([[0.1, 0.2, 0.9]]))
    z = model.h(x0, offsets) + rng.normal(0, 3, (1, 2 * len(_rn(D))))
    missing = [1, 4]
    z_missing = z.copy()
    z_missing[0, missing] = np.nan
    # H is row-local: dropping readings leaves the other rows of H as they were.
    H = model.jacobian(x0[0], offsets[0])
    keep = np.setdiff1d(np.arange(z.shape[1]), missing)
    R = model.noise_covariance(2)[np.ix_(keep, keep)]
    x_expected, P_expected, nis = _hand_update(x0[0], P0[0], z[0, keep], H[keep], model.h(x0[0], offsets[0])[keep], R)
    engine = engine_type(settings, model, x0, P0)
    report = engine.update(z_missing, offsets)
    np.testing.assert_allclose(engine.x[0], x_expected, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(engine.P[0], P_expected, rtol=1e-10, atol=1e-12)
    assert report.used[0] == keep.size and report.nis[0] == pytest.approx(nis, rel=1e-9)


def test_silent_formation_and_zero_step_leave_the_state_unchanged(engine_type):
    rng = np.random.default_rng(12)
    model = RssMeasurementModel(RN_2D, PAPER_LOG)
    x0, P0 = _start(2, 3, rng)
    engine = engine_type(FilterSettings(D=2, robust=RobustUpdate("huber")), model, x0, P0)
    engine.predict(np.zeros(3))
    np.testing.assert_array_equal(engine.x, x0)
    np.testing.assert_array_equal(engine.P, P0)
    offsets = np.broadcast_to(BODY[2], (3, 2, 2))
    z = model.h(x0, offsets)
    z[1] = np.nan
    report = engine.update(z, offsets)
    np.testing.assert_array_equal(engine.x[1], x0[1])
    np.testing.assert_array_equal(engine.P[1], P0[1])
    assert report.used.tolist() == [12, 0, 12] and np.isnan(report.nis[1])
    assert not np.allclose(engine.P[0], P0[0])


def test_bad_values_never_reach_the_state(engine_type):
    rng = np.random.default_rng(13)
    model = RssMeasurementModel(RN_2D, PAPER_LOG)
    x0, P0 = _start(2, 3, rng)
    offsets = np.broadcast_to(BODY[2], (3, 2, 2)).copy()
    z = model.h(x0, offsets) + rng.normal(0, 3, (3, 12))
    z_nan, z_bad = z.copy(), z.copy()
    z_nan[:, [0, 5, 7]] = np.nan
    z_bad[0, [0, 5, 7]] = [np.inf, -np.inf, np.nan]
    z_bad[1, [0, 5, 7]] = np.nan
    z_bad[2, [0, 5, 7]] = -np.inf
    clean = engine_type(FilterSettings(D=2), model, x0, P0)
    dirty = engine_type(FilterSettings(D=2), model, x0, P0)
    clean.update(z_nan, offsets)
    dirty.update(z_bad, offsets)
    np.testing.assert_array_equal(dirty.x, clean.x)
    np.testing.assert_array_equal(dirty.P, clean.P)
    # A node whose offset is not finite has all its readings treated as missing.
    offsets[0, 1] = np.nan
    report = dirty.update(z, offsets)
    assert report.used.tolist() == [6, 12, 12]
    assert np.all(np.isfinite(dirty.x)) and np.all(np.isfinite(dirty.P))


def test_invalid_inputs_are_clear_errors(engine_type):
    model = RssMeasurementModel(RN_2D, PAPER_LOG)
    x0, P0 = _start(2, 2, np.random.default_rng(0))
    engine = engine_type(FilterSettings(D=2), model, x0, P0)
    with pytest.raises(ValueError, match="time steps"):
        engine.predict(np.array([0.1, -0.1]))
    with pytest.raises(ValueError, match="time steps"):
        engine.predict(np.array([0.1, np.nan]))
    with pytest.raises(ValueError, match="z must be"):
        engine.update(np.zeros((2, 11)), np.zeros((2, 2, 2)))
    with pytest.raises(ValueError, match="x0 must be"):
        engine_type(FilterSettings(D=3), RssMeasurementModel(RN_3D, PAPER_LOG), x0, P0)
    with pytest.raises(ValueError, match="robust kind"):
        RobustUpdate(kind="cauchy")


def test_gate_threshold_is_chi2_quantile():
    assert RobustUpdate("gate", gate_probability=0.95).gate_threshold == pytest.approx(chi2.ppf(0.95, 1))


@pytest.mark.parametrize("kind", ["huber", "gate"])
def test_robust_update_resists_one_nlos_reading(engine_type, kind):
    rng = np.random.default_rng(14)
    model = RssMeasurementModel(RN_2D, PAPER_LOG)
    x0, P0 = _start(2, 1, rng)
    P0 = np.diag([0.2, 0.2, 0.1, 0.1])[None]
    offsets = np.broadcast_to(BODY[2], (1, 2, 2))
    z = model.h(x0, offsets)
    z[0, 2] -= 25.0  # one link behind a wall
    moved = {}
    for name in ("none", kind):
        engine = engine_type(FilterSettings(D=2, robust=RobustUpdate(name)), model, x0, P0)
        report = engine.update(z, offsets)
        moved[name] = np.linalg.norm(engine.x[0, :2] - x0[0, :2])
    if kind == "gate":  # the outlier is dropped; the other readings are exact
        assert report.rejected[0] == 1 and report.used[0] == 11
        assert moved["gate"] < 1e-9 < 0.5 < moved["none"]
    else:  # bounded influence: the outlier's R is inflated, not removed
        assert moved["huber"] < 0.5 * moved["none"]


def test_drss_model_differences_against_the_reference_rn():
    rn = RN_2D
    gains = np.array([3.0, -2.0, 1.0, 0.5, -1.5, -1.0])  # per-RN receive offsets, unknown to the filter
    truth = LogDistance(A=-42.0, n=2.1, sigma=2.0)
    reference_rn = 2
    baseline = np.linalg.norm(rn - rn[reference_rn], axis=1)
    reference = truth.mean_rss(baseline) + gains
    filter_model = LogDistance(A=-35.0, n=2.1, sigma=2.0)  # A off by 7 dB: DRSS does not care
    model = RssMeasurementModel(rn, filter_model, None, reference_rn, reference_rss=reference, reference_variance=0.5)
    x = np.array([3.0, 2.0, 0.0, 0.0])
    offsets = np.array([[0.0, 0.0], [0.0, -0.5]])
    z = truth.mean_rss(np.linalg.norm(x[:2] + offsets[:, None] - rn, axis=-1)) + gains
    differenced = model.measurements(z.ravel())
    assert np.all(np.isnan(differenced[[reference_rn, 6 + reference_rn]]))
    ok = np.isfinite(differenced)
    np.testing.assert_allclose(differenced[ok], model.h(x, offsets)[ok], atol=1e-12)
    R = model.noise_covariance(2)
    assert R[0, 0] == pytest.approx(4.5) and R[0, 6] == pytest.approx(0.5) and R[0, 1] == 0.0
    with pytest.raises(ValueError, match="reference_rss"):
        RssMeasurementModel(rn, filter_model, None, reference_rn)


def test_initial_state_from_readings():
    model = RssMeasurementModel(RN_2D, PAPER_LOG)
    host = np.array([[5.0, 2.5], [14.0, 1.0]])
    offsets = np.broadcast_to(BODY[2], (2, 2, 2))
    z = model.h(np.concatenate([host, np.zeros((2, 2))], axis=1), offsets)
    z[1, :6] = np.nan  # formation 1 only heard through its second node
    x0, P0 = initial_state(z, offsets, model)
    assert x0.shape == (2, 4) and P0.shape == (2, 4, 4)
    assert np.all(np.linalg.norm(x0[:, :2] - host, axis=1) < 3.0)
    np.testing.assert_array_equal(x0[:, 2:], 0.0)
    np.testing.assert_array_equal(P0[0], np.diag([9.0, 9.0, 1.0, 1.0]))
    z[0] = np.nan
    with pytest.raises(ValueError, match=r"formations \[0\]"):
        initial_state(z, offsets, model)
