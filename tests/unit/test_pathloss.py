"""Path-loss models and calibration fits (issue 3 acceptance: continuity, fit recovery)."""

import numpy as np
import pytest
from cofuse.shared.pathloss import (
    D_MIN,
    IEEE802154,
    PAPER_IEEE,
    PAPER_LOG,
    LogDistance,
    PathLossModel,
    compare_models,
    fit_log_distance,
    link_bias,
)

TRUE = LogDistance(A=-40.0, n=2.2, sigma=3.0)


def _samples(rng, count=2000, model=TRUE):
    d = np.exp(rng.uniform(np.log(0.5), np.log(20.0), count))
    return d, model.mean_rss(d) + rng.normal(0.0, model.sigma, count)


def _nlos(rng, rss, fraction=0.1):
    hit = rng.random(rss.size) < fraction
    return rss - np.where(hit, rng.normal(8.0, 5.0, rss.size), 0.0)


def test_log_model_sign_and_values():
    assert PAPER_LOG.mean_rss(1.0) == pytest.approx(-37.3420)
    assert PAPER_LOG.mean_rss(10.0) == pytest.approx(-37.3420 - 19.236)
    assert isinstance(PAPER_LOG, PathLossModel) and isinstance(PAPER_IEEE, PathLossModel)


def test_ieee_continuous_at_8m():
    left = PAPER_IEEE.mean_rss(8.0 - 1e-9)
    right = PAPER_IEEE.mean_rss(8.0 + 1e-9)
    assert abs(left - right) < 0.3
    assert PAPER_IEEE.mean_rss(1.0) == pytest.approx(-0.1 - 40.2)
    assert PAPER_IEEE.mean_rss(16.0) == pytest.approx(-0.1 - 58.5 - 33 * np.log10(2))


@pytest.mark.parametrize("model", [PAPER_LOG, PAPER_IEEE, LogDistance(-45, 3.1, 4, d0=2.0)])
def test_slope_matches_finite_difference_and_guard(model):
    d = np.array([0.3, 1.0, 2.5, 7.9, 8.1, 15.0, 31.0])
    eps = 1e-6
    numeric = (model.mean_rss(d + eps) - model.mean_rss(d - eps)) / (2 * eps)
    np.testing.assert_allclose(model.slope(d), numeric, rtol=1e-6)
    close = np.array([0.0, 1e-3, D_MIN / 2])
    np.testing.assert_array_equal(model.mean_rss(close), model.mean_rss(D_MIN))
    np.testing.assert_array_equal(model.slope(close), 0.0)
    assert np.all(np.isfinite(model.mean_rss(close)))


def test_models_reject_bad_parameters():
    with pytest.raises(ValueError, match="sigma"):
        LogDistance(-40, 2, 0.0)
    with pytest.raises(ValueError, match="d_min"):
        IEEE802154(d_min=0.0)


def test_fit_recovers_log_model():
    rng = np.random.default_rng(3)
    d, rss = _samples(rng)
    for robust in (False, True):
        fit = fit_log_distance(d, rss, robust=robust)
        assert abs(fit.model.A - TRUE.A) < 0.5
        assert abs(fit.model.n - TRUE.n) < 0.05
        assert abs(fit.residual_sigma - 3.0) < 0.2
        assert fit.n_samples == 2000 and fit.robust is robust and fit.rx_offsets is None


def test_robust_fit_survives_nlos_and_least_squares_does_not():
    rng = np.random.default_rng(4)
    d, rss = _samples(rng)
    rss = _nlos(rng, rss)
    plain = fit_log_distance(d, rss)
    robust = fit_log_distance(d, rss, robust=True)
    assert abs(robust.model.A - TRUE.A) < 0.5
    assert abs(robust.model.n - TRUE.n) < 0.05
    assert abs(plain.model.A - TRUE.A) > 0.5  # least squares is pulled down by the NLOS tail
    assert abs(robust.model.A - TRUE.A) < 0.5 * abs(plain.model.A - TRUE.A)


def test_robust_sigma_of_whole_dbm_readings_on_a_few_link_lengths_stays_near_the_truth():
    # Calibration links have a few fixed lengths (RNs on a grid, a formation's body offsets) and
    # radios report whole dBm: the residuals sit on a few lattices, and their MAD-based scale
    # jumps between a few values. The fuser's consistency monitor restarts a track once σ is
    # about 10 % under the truth (the live demo's bad runs: σ 2.45 dB for 3.0), so every fit of
    # 800 such readings must stay within 10 % of it, and the fits must agree to within 0.1 dB.
    lengths = np.array([0.5, 5.0, 8.0, 9.434, 16.0, 16.763, 24.0, 24.515])
    truth = np.sqrt(TRUE.sigma ** 2 + 1 / 12)  # rounding to whole dBm adds 1/12 dB²
    sigmas = []
    for seed in range(40):
        rng = np.random.default_rng(seed)
        d = rng.choice(lengths, 800)
        rss = np.round(TRUE.mean_rss(d) + rng.normal(0.0, TRUE.sigma, d.size))
        sigmas.append(fit_log_distance(d, rss, robust=True).model.sigma)
    sigmas = np.array(sigmas)
    assert np.all(np.abs(sigmas / truth - 1) < 0.10), sigmas.round(2)
    assert sigmas.std() < 0.1 and abs(sigmas.mean() / truth - 1) < 0.02


def test_max_range_keeps_only_near_samples():
    rng = np.random.default_rng(5)
    d, rss = _samples(rng)
    fit = fit_log_distance(d, rss, max_range=8.1)
    assert fit.n_samples == int(np.sum(d <= 8.1)) and fit.max_range == 8.1
    assert abs(fit.model.n - TRUE.n) < 0.1


def test_offsets_recovered_with_mean_zero():
    rng = np.random.default_rng(6)
    count = 3000
    rx_true = np.array([2.0, -1.0, 0.5, -1.5])
    tx_true = np.array([1.0, -1.0, 0.0])
    rx = rng.integers(0, 4, count)
    tx = rng.integers(0, 3, count)
    d = np.exp(rng.uniform(np.log(0.5), np.log(20.0), count))
    rss = TRUE.mean_rss(d) + rx_true[rx] + tx_true[tx] + rng.normal(0, 3.0, count)
    fit = fit_log_distance(d, rss, rx_index=rx, tx_index=tx)
    np.testing.assert_allclose(fit.rx_offsets, rx_true, atol=0.3)
    np.testing.assert_allclose(fit.tx_offsets, tx_true, atol=0.3)
    assert abs(fit.rx_offsets.sum()) < 1e-9 and abs(fit.tx_offsets.sum()) < 1e-9
    assert abs(fit.model.A - TRUE.A) < 0.5
    # The offsets model explains the data better than the plain one, by the information criterion.
    assert fit.bic < fit_log_distance(d, rss).bic


def test_offset_index_without_samples_gets_zero():
    rng = np.random.default_rng(7)
    d, rss = _samples(rng, 500)
    rx = rng.integers(0, 2, 500) * 2  # only indices 0 and 2 observed
    fit = fit_log_distance(d, rss, rx_index=rx, n_rx=4)
    assert fit.rx_offsets.shape == (4,)
    assert fit.rx_offsets[1] == 0.0 and fit.rx_offsets[3] == 0.0


def test_fit_drops_non_finite_and_rejects_bad_input():
    rng = np.random.default_rng(8)
    d, rss = _samples(rng, 200)
    rss[:10] = np.nan
    assert fit_log_distance(d, rss).n_samples == 190
    with pytest.raises(ValueError, match="> 0"):
        fit_log_distance(np.r_[d, -1.0], np.r_[rss, -50.0])
    with pytest.raises(ValueError, match="samples"):
        fit_log_distance([1.0, 1.0, 1.0], [-40.0, -41.0, -39.0])


def test_compare_models_picks_the_truth():
    rng = np.random.default_rng(9)
    d, rss = _samples(rng, 1000, model=PAPER_LOG)
    scores = compare_models(
        d, rss, {"ieee": PAPER_IEEE, "log": PAPER_LOG, "off": LogDistance(-30, 1.9236, 3)},
        {"ieee": 1, "log": 3, "off": 3},
    )
    assert [s.name for s in scores][0] == "log"
    assert [s.bic for s in scores] == sorted(s.bic for s in scores)
    off = next(s for s in scores if s.name == "off")
    assert off.bias == pytest.approx(-7.342, abs=0.3)
    assert scores[0].residual_sigma == pytest.approx(3.013, abs=0.2)


def test_link_bias():
    bias = link_bias(np.array([1.0, 2.0, 3.0]), np.array([10.0, 20.0]), [2, 0], [1, 0, 1])
    np.testing.assert_array_equal(bias, [[23, 21], [13, 11], [23, 21]])
    np.testing.assert_array_equal(link_bias(None, None, [0, 1], [0]), np.zeros((1, 2)))
