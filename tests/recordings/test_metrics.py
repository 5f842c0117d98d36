"""The paper's indices (Section V.C) on hand-placed robots with known answers (tolerance 1e-12)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from recordings import metrics

TOL = 1e-12


@pytest.fixture(autouse=True)
def _raise_on_fp():
    old = np.seterr(all="raise")
    yield
    np.seterr(**old)


def circle(n: int, r: float = 2.0, centre: tuple[float, float] = (10.0, 5.0), arc: float = 2 * math.pi):
    """n robots evenly on an arc of a circle (closed circle: arc = 2 pi, endpoint excluded)."""
    a = np.linspace(0.0, arc, n, endpoint=arc < 2 * math.pi)
    return np.stack([centre[0] + r * np.cos(a), centre[1] + r * np.sin(a)], axis=-1)


def test_tracking_error_zero_and_constant_offset():
    c0 = 0.1
    assert metrics.tracking_error(np.full(30, c0), c0) == pytest.approx(0.0, abs=TOL)
    assert metrics.tracking_error(np.full(30, c0 + 0.01), c0) == pytest.approx(0.01, abs=TOL)


def test_tracking_error_hand_computed():
    # errors 0.03, -0.04 -> sqrt((0.0009 + 0.0016) / 2)
    assert metrics.tracking_error(np.array([0.13, 0.06]), 0.1) == pytest.approx(math.sqrt(0.00125), abs=TOL)


def test_tracking_error_vectorised_with_c0_per_step():
    c = np.array([[0.1, 0.1, 0.1], [0.21, 0.21, 0.21]])
    np.testing.assert_allclose(metrics.tracking_error(c, np.array([0.1, 0.2])), [0.0, 0.01], atol=TOL)


@pytest.mark.parametrize("n", [3, 4, 30])
def test_formation_error_zero_on_even_circle_arc_and_chain(n):
    assert metrics.formation_error(circle(n)) == pytest.approx(0.0, abs=TOL)
    assert metrics.formation_error(circle(n, arc=1.5 * math.pi)) == pytest.approx(0.0, abs=TOL)
    chain = np.stack([np.linspace(0, 7, n), np.linspace(1, -2, n)], axis=-1)
    assert metrics.formation_error(chain) == pytest.approx(0.0, abs=TOL)


def test_formation_error_uneven_hand_computed():
    # gaps 5, 1, 2: followers see 1 - 5 = -4 and 2 - 1 = 1 -> sqrt((16 + 1) / 2)
    x = np.array([[0.0, 0.0], [3.0, 4.0], [3.0, 5.0], [3.0, 7.0]])
    assert metrics.formation_error(x) == pytest.approx(math.sqrt(8.5), abs=TOL)
    # gaps 1, 2, 3 on a line -> sqrt((1 + 1) / 2) = 1
    assert metrics.formation_error(np.array([[0.0, 0], [1, 0], [3, 0], [6, 0]])) == pytest.approx(1.0, abs=TOL)


def test_formation_error_undefined_below_three_robots():
    assert metrics.formation_error(np.array([[1.0, 2.0]])) is None
    assert metrics.formation_error(np.zeros((10, 2, 2))) is None
    assert metrics.mean_spacing(np.zeros((10, 1, 2))) is None


def test_formation_error_and_spacing_vectorised_over_steps():
    uneven = np.array([[0.0, 0.0], [3.0, 4.0], [3.0, 5.0], [3.0, 7.0]])
    x = np.stack([circle(4), uneven])
    np.testing.assert_allclose(metrics.formation_error(x), [0.0, math.sqrt(8.5)], atol=TOL)
    np.testing.assert_allclose(metrics.mean_spacing(x), [2 * math.sqrt(2), 8 / 3], atol=TOL)


def test_settling_time_and_first_below():
    t = np.arange(6) * 0.5
    ratio = np.array([1.0, 0.01, 0.2, 0.04, 0.03, 0.01])
    assert metrics.first_below(t, ratio) == 0.5
    assert metrics.settling_time(t, ratio) == 1.5
    assert metrics.settling_time(t, np.full(6, 0.01)) == 0.0
    assert metrics.settling_time(t, np.append(ratio[:-1], 0.5)) is None
    assert metrics.first_below(t, np.ones(6)) is None


def test_relative_is_nan_where_the_scale_is_zero():
    np.testing.assert_array_equal(metrics.relative(np.array([1.0, 1.0]), np.array([2.0, 0.0])), [0.5, np.nan])


def test_summary_window():
    t = np.arange(5.0)
    e = np.array([4.0, 3.0, 2.0, 1.0, 0.0])
    s = metrics.summarise(t, e, e / 100, t_from=2.0)
    assert (s.final, s.mean, s.max, s.settled_at, s.t_from) == (0.0, 1.0, 2.0, 0.0, 2.0)
