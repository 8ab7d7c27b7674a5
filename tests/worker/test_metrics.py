"""The seven merge metrics (paper eqs. 1-7) against values computed by hand."""

from __future__ import annotations

import numpy as np
import pytest

from worker.perception.cloud import Cloud
from worker.perception.metrics import diameter, merge_metrics

# B: three points on the unit axes of the z = 0 plane, pure red / green / blue.
B = Cloud(np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float),
          np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1]], float))
# R (T already registered onto B): four points.
R = Cloud(np.array([[0, 0, 0.1], [1, 0, 0.5], [5, 5, 5], [10, 10, 10]], float),
          np.array([[0.5, 0, 0], [0, 0, 0], [1, 1, 1], [0, 0, 0]], float))
DELTA = 0.2
M = merge_metrics(B, R, DELTA)

# Nearest neighbours of B's points in R:
#   b0 (0,0,0) -> r0 (0,0,0.1), distance 0.1            (< delta: overlapping)
#   b1 (1,0,0) -> r1 (1,0,0.5), distance 0.5
#   b2 (0,1,0) -> r0 (0,0,0.1), distance sqrt(1 + 0.01) = 1.0049876


def test_eq1_overlap():
    assert M.overlap == pytest.approx(1 / 3)  # only b0 is within delta


def test_eq2_distance_error():
    assert M.d_err == pytest.approx((0.1 + 0.5 + np.sqrt(1.01)) / 3)  # 0.5349959


def test_eq3_colour_error():
    # over the overlapping points only: |(1,0,0) - (0.5,0,0)| = 0.5
    assert M.c_err == pytest.approx(0.5)


def test_eq4_average_colour_difference():
    # r+g+b: B = 1, 1, 1 (mean 1); R = 0.5, 0, 3, 0 (mean 0.875)
    assert M.c_avg == pytest.approx(0.125)


def test_eq5_colour_deviation_difference():
    # population std of R's sums: deviations -0.375, -0.875, 2.125, -0.875 -> var 6.1875 / 4
    assert M.c_dev == pytest.approx(np.sqrt(1.546875))  # 1.2437343; B's std is 0
    assert M.c_dev == pytest.approx(1.2437343, abs=1e-6)


def test_eq6_size_difference():
    assert M.size == 1.0  # |3 - 4|


def test_eq7_spread_difference():
    # B's diameter: |b1 - b2| = sqrt 2; R's: |r0 - r3| = sqrt(100 + 100 + 9.9^2) = sqrt(298.01)
    assert M.spread == pytest.approx(np.sqrt(298.01) - np.sqrt(2))  # 15.8487525
    assert M.spread == pytest.approx(15.8487525, abs=1e-6)


def test_identical_clouds_are_a_perfect_merge(rng):
    c = Cloud(rng.normal(size=(300, 3)), rng.random((300, 3)))
    m = merge_metrics(c, c, 0.01)
    assert (m.overlap, m.d_err, m.c_err, m.c_avg, m.c_dev, m.size, m.spread) == (1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


def test_colourless_clouds_give_nan_colour_metrics(rng):
    c = Cloud(rng.normal(size=(20, 3)))
    m = merge_metrics(c, c, 0.01)
    assert np.isnan(m.c_err) and np.isnan(m.c_avg) and np.isnan(m.c_dev) and m.overlap == 1.0


@pytest.mark.parametrize("shape", ["blob", "planar", "line", "tiny"])
def test_diameter_matches_brute_force(rng, shape):
    n = 1500
    pts = {"blob": rng.normal(size=(n, 3)) * [3, 1, 0.2],
           "planar": np.c_[rng.normal(size=(n, 2)), np.zeros(n)] @ np.linalg.qr(rng.normal(size=(3, 3)))[0],
           "line": np.outer(rng.normal(size=n), [0.3, -1, 2]) + 5,
           "tiny": rng.normal(size=(5, 3))}[shape]
    brute = np.sqrt(((pts[:, None] - pts[None]) ** 2).sum(-1).max())
    assert diameter(pts) == pytest.approx(brute, rel=1e-9)
