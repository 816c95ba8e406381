"""The per-epoch baselines: NLS multilateration and the weighted centroid."""

from __future__ import annotations

import numpy as np
from cofuse.shared import pathloss
from cofuse.shared.baselines import (
    link_distances,
    multilaterate,
    search_box,
    weighted_centroid,
)
from cofuse.shared.geometry import FloorOutline

RN = np.array([[0.0, 0.0], [8.0, 0.0], [8.0, 6.0], [0.0, 6.0]])
MODEL = pathloss.LogDistance(A=-40.0, n=2.0, sigma=2.0)


def readings(host, offsets, heights=None, bias=None):
    z = MODEL.mean_rss(link_distances(np.asarray(host, float), offsets, RN, heights))
    return z if bias is None else z + bias


def test_nls_recovers_the_host_from_noise_free_readings_of_a_formation():
    offsets = np.array([[0.0, 0.0], [0.0, -0.5]])
    bias = np.array([[1.0, -2.0, 0.5, 0.0], [3.0, 0.0, 0.0, -1.0]])
    z = readings([2.5, 4.0], offsets, bias=bias)
    z[1, 2] = np.nan                                     # a missing reading
    np.testing.assert_allclose(multilaterate(z, RN, offsets, MODEL, bias), [2.5, 4.0], atol=1e-6)


def test_nls_uses_slant_ranges_with_heights():
    offsets = np.zeros((1, 2))
    heights = np.array([[-1.0, -0.7, -1.2, -0.9]])
    z = readings([5.0, 1.5], offsets, heights)
    np.testing.assert_allclose(multilaterate(z, RN, offsets, MODEL, None, heights), [5.0, 1.5],
                               atol=1e-6)
    flat = multilaterate(z, RN, offsets, MODEL)          # ignoring the heights misplaces it
    assert np.linalg.norm(flat - [5.0, 1.5]) > 0.02


def test_nls_stays_in_its_box_and_on_the_floor():
    offsets = np.zeros((1, 2))
    z = readings([4.0, 3.0], offsets) - 30.0             # "very far from everything"
    lower, upper = search_box(RN)
    fix = multilaterate(z, RN, offsets, MODEL)
    assert np.all(fix >= lower - 1e-9) and np.all(fix <= upper + 1e-9)
    outline = FloorOutline([[1, 1], [7, 1], [7, 5], [1, 5]])
    fix = multilaterate(readings([0.2, 0.2], offsets), RN, offsets, MODEL, outline=outline)
    np.testing.assert_allclose(fix, [1.0, 1.0], atol=1e-6)


def test_the_centroid_weights_the_strongest_readings_by_power():
    offsets = np.zeros((1, 2))
    z = np.array([[-50.0, -60.0, -70.0, -90.0]])
    w = 10.0 ** (np.array([0.0, -1.0, -2.0]))
    expected = (w[:, None] * RN[:3]).sum(0) / w.sum()
    np.testing.assert_allclose(weighted_centroid(z, RN, offsets), expected)
    # The offset model is removed first: a +20 dB receiver gain no longer makes rn2 "near".
    bias = np.array([[0.0, 0.0, 20.0, 0.0]])
    np.testing.assert_allclose(weighted_centroid(z + bias, RN, offsets, bias), expected)
    # A node's reading locates the host at the RN minus that node's offset.
    moved = weighted_centroid(z, RN, np.array([[1.0, 0.5]]), strongest=1)
    np.testing.assert_allclose(moved, RN[0] - [1.0, 0.5])


def test_no_readings_no_fix():
    z = np.full((2, 4), np.nan)
    assert np.isnan(weighted_centroid(z, RN, np.zeros((2, 2)))).all()
    assert np.isnan(multilaterate(z, RN, np.zeros((2, 2)), MODEL)).all()
