"""Tests of sitl.metrics against hand-computed or independently computed oracles."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.optimize import brentq

from sitl.metrics import (
    SYNC_VARIANTS,
    StepInfo,
    SyncResult,
    overshoot_pct,
    rise_time_s,
    rms_error_m,
    settling_time_s,
    step_info,
    sync_index,
)

# --------------------------------------------------------------------------------------------
# eq. 49: RMS position error
# --------------------------------------------------------------------------------------------


def test_rms_constant_offset_3_4_is_5() -> None:
    t = np.linspace(0.0, 10.0, 501)
    leader = np.column_stack([np.cos(t), np.sin(t)])
    follower = leader - np.array([3.0, 4.0])
    total, per_axis = rms_error_m(leader, follower)
    assert isinstance(total, float)
    assert total == pytest.approx(5.0, abs=1e-12)
    np.testing.assert_allclose(per_axis, [3.0, 4.0], atol=1e-12)


def test_rms_exact_small_case() -> None:
    # errors (1, 0), (-1, 2): total = sqrt((1 + 5)/2) = sqrt(3); per axis sqrt(1), sqrt(2)
    total, per_axis = rms_error_m([[1.0, 0.0], [0.0, 2.0]], [[0.0, 0.0], [1.0, 0.0]])
    assert total == pytest.approx(math.sqrt(3.0), rel=1e-15)
    np.testing.assert_allclose(per_axis, [1.0, math.sqrt(2.0)], rtol=1e-15)


def test_rms_of_sine_error_is_amplitude_over_sqrt2() -> None:
    n = 1000
    t = np.arange(n) / n  # exactly 3 periods below, no end-point duplicate
    err = 0.7 * np.sin(2 * np.pi * 3 * t)
    total, per_axis = rms_error_m(err, np.zeros(n))
    assert total == pytest.approx(0.7 / math.sqrt(2.0), rel=1e-12)
    assert per_axis.shape == (1,)


def test_rms_total_squared_is_sum_of_axis_squares() -> None:
    rng = np.random.default_rng(7)
    a, b = rng.normal(size=(2, 200, 3))
    total, per_axis = rms_error_m(a, b)
    assert total**2 == pytest.approx(float(np.sum(per_axis**2)), rel=1e-12)


def test_rms_batch_equals_loop_exactly() -> None:
    rng = np.random.default_rng(11)
    a = rng.normal(size=(5, 300, 2))
    b = rng.normal(size=(5, 300, 2))
    total, per_axis = rms_error_m(a, b)
    assert total.shape == (5,) and per_axis.shape == (5, 2)
    for i in range(5):
        t_i, p_i = rms_error_m(a[i], b[i])
        assert total[i] == t_i
        np.testing.assert_array_equal(per_axis[i], p_i)


@pytest.mark.parametrize(
    ("a", "b", "match"),
    [
        (np.zeros((10, 2)), np.zeros((10, 3)), "same shape"),
        (np.zeros((2, 3, 4, 5)), np.zeros((2, 3, 4, 5)), "must have shape"),
        (np.zeros((0, 2)), np.zeros((0, 2)), "empty"),
        (np.zeros((3, 2), dtype=complex), np.zeros((3, 2)), "real-valued"),
    ],
)
def test_rms_bad_shapes_raise(a: np.ndarray, b: np.ndarray, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        rms_error_m(a, b)


def test_rms_nan_propagates() -> None:
    a = np.zeros((4, 2))
    a[2, 1] = np.nan
    total, per_axis = rms_error_m(a, np.zeros((4, 2)))
    assert math.isnan(total) and per_axis[0] == 0.0 and math.isnan(per_axis[1])


# --------------------------------------------------------------------------------------------
# eq. 50: phase synchronisation index
# --------------------------------------------------------------------------------------------

FS = 100.0  # Hz
F0 = 0.5  # Hz: period 2 s
T = np.arange(0.0, 20.3, 1.0 / FS)  # a non-integer number of periods: edges matter


@pytest.mark.parametrize("variant", SYNC_VARIANTS)
def test_sync_identical_sines_is_one(variant: str) -> None:
    x = 1.5 + np.sin(2 * np.pi * F0 * T) + 0.01 * T
    res = sync_index(x, x, variant=variant)  # type: ignore[arg-type]
    assert isinstance(res, SyncResult)
    assert abs(res.r - 1.0) < 1e-9
    assert abs(res.mean_phase_lag_rad) < 1e-9


@pytest.mark.parametrize("variant", SYNC_VARIANTS)
def test_sync_quarter_period_delay(variant: str) -> None:
    leader = np.sin(2 * np.pi * F0 * T)
    follower = np.sin(2 * np.pi * F0 * (T - 0.25 / F0))  # follower lags by a quarter period
    res = sync_index(leader, follower, variant=variant)  # type: ignore[arg-type]
    assert res.r > 0.99
    assert abs(res.mean_phase_lag_rad - np.pi / 2) < 0.02
    # leading instead of lagging flips the sign
    res_lead = sync_index(follower, leader, variant=variant)  # type: ignore[arg-type]
    assert abs(res_lead.mean_phase_lag_rad + np.pi / 2) < 0.02


def test_sync_sine_vs_independent_noise_is_small() -> None:
    rng = np.random.default_rng(20240501)
    leader = np.sin(2 * np.pi * F0 * T)
    follower = rng.normal(size=T.size)
    assert sync_index(leader, follower).r < 0.2


def test_sync_anti_phase_cos() -> None:
    x = np.cos(2 * np.pi * F0 * T)
    res = sync_index(x, -x)
    assert res.r > 0.99
    assert abs(abs(res.mean_phase_lag_rad) - np.pi) < 0.02


def test_sync_circular_variance_is_one_minus_r_exactly() -> None:
    rng = np.random.default_rng(3)
    a = rng.normal(size=(4, 200, 2))
    b = a + rng.normal(scale=0.5, size=a.shape)
    single = sync_index(a[0], b[0])
    assert single.circular_variance == 1.0 - single.r
    np.testing.assert_array_equal(single.circular_variance_per_axis, 1.0 - single.r_per_axis)
    batch = sync_index(a, b)
    np.testing.assert_array_equal(batch.circular_variance, 1.0 - batch.r)
    np.testing.assert_array_equal(batch.circular_variance_per_axis, 1.0 - batch.r_per_axis)


@pytest.mark.parametrize("variant", SYNC_VARIANTS)
def test_sync_batch_equals_loop_exactly(variant: str) -> None:
    rng = np.random.default_rng(5)
    a = np.cumsum(rng.normal(size=(3, 256, 2)), axis=1)
    b = a + rng.normal(scale=2.0, size=a.shape)
    b[1, :, 1] = 4.0  # one degenerate axis in the batch: nan must also match
    batch = sync_index(a, b, variant=variant)  # type: ignore[arg-type]
    assert batch.r.shape == (3,) and batch.r_per_axis.shape == (3, 2)
    for i in range(3):
        one = sync_index(a[i], b[i], variant=variant)  # type: ignore[arg-type]
        assert batch.r[i] == one.r
        assert batch.mean_phase_lag_rad[i] == one.mean_phase_lag_rad
        np.testing.assert_array_equal(batch.r_per_axis[i], one.r_per_axis)
        np.testing.assert_array_equal(
            batch.mean_phase_lag_rad_per_axis[i], one.mean_phase_lag_rad_per_axis
        )


def test_sync_one_d_equals_single_axis_column() -> None:
    x = np.sin(2 * np.pi * F0 * T)
    y = np.sin(2 * np.pi * F0 * T - 0.3)
    a, b = sync_index(x, y), sync_index(x[:, None], y[:, None])
    assert a.r == b.r and a.mean_phase_lag_rad == b.mean_phase_lag_rad
    assert a.r_per_axis.shape == (1,)


def test_sync_multi_axis_per_axis_and_combined() -> None:
    w = 2 * np.pi * F0
    leader = np.column_stack([np.cos(w * T), np.sin(w * T)])
    follower = np.column_stack([np.cos(w * T - 0.5), np.sin(w * T - 0.5)])
    res = sync_index(leader, follower)
    np.testing.assert_allclose(res.r_per_axis, [1.0, 1.0], atol=1e-2)
    np.testing.assert_allclose(res.mean_phase_lag_rad_per_axis, [0.5, 0.5], atol=0.02)
    assert abs(res.mean_phase_lag_rad - 0.5) < 0.02
    # combined z is the mean of the per-axis z (mean over time and axes)
    z_axes = res.r_per_axis * np.exp(1j * res.mean_phase_lag_rad_per_axis)
    z = np.mean(z_axes)
    assert res.r == pytest.approx(abs(z), abs=1e-12)
    assert res.mean_phase_lag_rad == pytest.approx(np.angle(z), abs=1e-12)


def test_sync_combined_is_not_mean_of_axis_r() -> None:
    # axis 0 lags by +π/2, axis 1 by −π/2: each R ≈ 1, but exp(iΔφ) cancels across axes
    w = 2 * np.pi * F0
    leader = np.column_stack([np.sin(w * T), np.sin(w * T)])
    follower = np.column_stack([np.sin(w * T - np.pi / 2), np.sin(w * T + np.pi / 2)])
    res = sync_index(leader, follower)
    assert np.all(res.r_per_axis > 0.99)
    assert res.r < 0.02


def test_sync_zero_variance_axis_is_nan_and_left_out() -> None:
    x = np.sin(2 * np.pi * F0 * T)
    leader = np.column_stack([x, np.full(T.size, 3.0)])
    follower = np.column_stack([x, np.full(T.size, 3.0)])
    res = sync_index(leader, follower)
    assert math.isnan(res.r_per_axis[1]) and math.isnan(res.mean_phase_lag_rad_per_axis[1])
    assert math.isnan(res.circular_variance_per_axis[1])
    assert res.r == res.r_per_axis[0] == pytest.approx(1.0, abs=1e-12)
    # nothing left: the combined value is nan
    flat = sync_index(np.full(50, 2.0), np.sin(np.arange(50.0)))
    assert math.isnan(flat.r) and math.isnan(flat.circular_variance)
    assert math.isnan(flat.mean_phase_lag_rad)


def test_sync_ramp_is_degenerate_for_detrended_and_velocity_only() -> None:
    ramp = 10.0 + 0.37 * np.arange(200.0)
    other = np.sin(np.arange(200.0) / 5.0)
    assert not math.isnan(sync_index(ramp, other, variant="mean_removed").r)
    assert math.isnan(sync_index(ramp, other, variant="detrended").r)
    assert math.isnan(sync_index(ramp, other, variant="velocity").r)


def test_sync_non_finite_sample_gives_nan_axis() -> None:
    x = np.sin(2 * np.pi * F0 * T)
    y = x.copy()
    y[10] = np.inf
    assert math.isnan(sync_index(x, y).r)


def test_sync_trim_zero_keeps_every_sample() -> None:
    # with trim=0 the index uses the full signal; for an exact-period sine it is still ~1
    n = 400
    x = np.sin(2 * np.pi * np.arange(n) / 100)
    y = np.sin(2 * np.pi * (np.arange(n) - 10) / 100)
    res = sync_index(x, y, trim=0.0)
    assert abs(res.r - 1.0) < 1e-9
    assert abs(res.mean_phase_lag_rad - 2 * np.pi * 10 / 100) < 1e-9


@pytest.mark.parametrize(
    ("a", "b", "kwargs", "match"),
    [
        (np.zeros((100, 2)), np.zeros((100, 3)), {}, "same shape"),
        (np.zeros((2, 2, 100, 1)), np.zeros((2, 2, 100, 1)), {}, "must have shape"),
        (np.zeros(3), np.zeros(3), {}, "at least 4 time samples"),
        (np.zeros((2, 3, 1)), np.zeros((2, 3, 1)), {}, "at least 4 time samples"),
        (np.zeros(100), np.zeros(100), {"trim": 0.5}, "trim"),
        (np.zeros(100), np.zeros(100), {"trim": -0.1}, "trim"),
        (np.zeros(100), np.zeros(100), {"variant": "phase"}, "variant"),
        (np.zeros(100), np.zeros(100), {"degenerate_rtol": -1.0}, "degenerate_rtol"),
        (np.zeros(100, dtype=complex), np.zeros(100), {}, "real-valued"),
    ],
)
def test_sync_bad_arguments_raise(
    a: np.ndarray, b: np.ndarray, kwargs: dict[str, Any], match: str
) -> None:
    with pytest.raises(ValueError, match=match):
        sync_index(a, b, **kwargs)


_finite = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False, allow_subnormal=False)


@settings(max_examples=60, deadline=None)
@given(
    data=st.data(),
    n=st.integers(min_value=4, max_value=64),
    d=st.integers(min_value=1, max_value=3),
    variant=st.sampled_from(SYNC_VARIANTS),
    trim=st.floats(0.0, 0.45),
)
def test_sync_r_in_unit_interval_property(
    data: st.DataObject, n: int, d: int, variant: str, trim: float
) -> None:
    a = data.draw(arrays(np.float64, (n, d), elements=_finite))
    b = data.draw(arrays(np.float64, (n, d), elements=_finite))
    res = sync_index(a, b, variant=variant, trim=trim)  # type: ignore[arg-type]
    for r in (res.r, *res.r_per_axis):
        assert math.isnan(r) or 0.0 <= r <= 1.0
    lags = np.concatenate([[res.mean_phase_lag_rad], res.mean_phase_lag_rad_per_axis])
    finite = lags[~np.isnan(lags)]
    assert np.all(np.abs(finite) <= np.pi)
    # the combined value is defined exactly when some axis is
    assert math.isnan(res.r) == bool(np.all(np.isnan(res.r_per_axis)))


# --------------------------------------------------------------------------------------------
# transient metrics
# --------------------------------------------------------------------------------------------

ZETA, WN = 0.5, 2.0
WD = WN * math.sqrt(1.0 - ZETA**2)
T_STEP = np.linspace(0.0, 30.0, 30001)  # dt = 1 ms; e^{-ζωn·30} ≈ 1e-13, so y[-1] = 1


def _second_order(t: np.ndarray | float) -> np.ndarray | float:
    """Unit-step response of ωn²/(s² + 2ζωn s + ωn²) (underdamped)."""
    return 1.0 - np.exp(-ZETA * WN * t) * (
        np.cos(WD * t) + ZETA / math.sqrt(1.0 - ZETA**2) * np.sin(WD * t)
    )


def _second_order_oracle() -> tuple[float, float, float]:
    """Rise time, overshoot [%] and 2 % settling time from the analytic response by root finding
    (independent of the sampled grid and of linear interpolation)."""
    t_peak = math.pi / WD
    t10 = brentq(lambda s: _second_order(s) - 0.1, 0.0, t_peak, xtol=1e-14)
    t90 = brentq(lambda s: _second_order(s) - 0.9, 0.0, t_peak, xtol=1e-14)
    overshoot = 100.0 * math.exp(-math.pi * ZETA / math.sqrt(1.0 - ZETA**2))
    coarse = np.linspace(0.0, 30.0, 3001)
    err = _second_order(coarse) - 1.0
    i = int(np.flatnonzero(np.abs(err) > 0.02)[-1])
    level = 0.02 if err[i] > 0 else -0.02
    t_settle = brentq(lambda s: _second_order(s) - 1.0 - level, coarse[i], coarse[i + 1])
    return t90 - t10, overshoot, t_settle


def test_second_order_step_against_oracle() -> None:
    rise, overshoot, settle = _second_order_oracle()
    assert round(overshoot, 2) == 16.30
    y = _second_order(T_STEP)
    assert rise_time_s(T_STEP, y) == pytest.approx(rise, abs=1e-6)
    assert overshoot_pct(T_STEP, y) == pytest.approx(overshoot, abs=1e-4)
    assert settling_time_s(T_STEP, y) == pytest.approx(settle, abs=1e-6)


def test_second_order_decreasing_step_same_metrics() -> None:
    rise, overshoot, settle = _second_order_oracle()
    y = 3.0 - 2.0 * _second_order(T_STEP)  # from 3 down to 1, undershooting below 1
    info = step_info(T_STEP, y)
    assert isinstance(info, StepInfo)
    assert info.y0 == 3.0 and info.y_final == pytest.approx(1.0, abs=1e-12)
    assert info.rise_time_s == pytest.approx(rise, abs=1e-6)
    assert info.overshoot_pct == pytest.approx(overshoot, abs=1e-4)
    assert info.settling_time_s == pytest.approx(settle, abs=1e-6)


TAU = 0.5
T_FIRST = np.linspace(0.0, 15.0, 15001)  # 30 τ


def test_first_order_rise_and_settling_time() -> None:
    y = 1.0 - np.exp(-T_FIRST / TAU)
    assert rise_time_s(T_FIRST, y) == pytest.approx(TAU * math.log(9.0), abs=1e-3)
    assert rise_time_s(T_FIRST, y) == pytest.approx(TAU * math.log(9.0), abs=1e-6)  # tighter
    assert overshoot_pct(T_FIRST, y) == 0.0
    # |y − 1| = e^{−t/τ} ≤ 0.02 from t = τ ln 50 on
    assert settling_time_s(T_FIRST, y) == pytest.approx(TAU * math.log(50.0), abs=1e-6)
    # 5 % band and 5–95 % rise
    assert settling_time_s(T_FIRST, y, band=0.05) == pytest.approx(TAU * math.log(20.0), abs=1e-6)
    assert rise_time_s(T_FIRST, y, lo=0.05, hi=0.95) == pytest.approx(
        TAU * math.log(19.0), abs=1e-6
    )


def test_first_order_decreasing_step_with_offset_and_shifted_time() -> None:
    t = T_FIRST + 7.0  # settling time is measured from t[0]
    y = 5.0 - 3.0 * (1.0 - np.exp(-T_FIRST / TAU))  # from 5 down to 2
    info = step_info(t, y)
    assert info.rise_time_s == pytest.approx(TAU * math.log(9.0), abs=1e-6)
    assert info.overshoot_pct == 0.0
    assert info.settling_time_s == pytest.approx(TAU * math.log(50.0), abs=1e-6)


def test_step_info_equals_individual_functions() -> None:
    y = 0.2 + 1.7 * _second_order(T_STEP)
    info = step_info(T_STEP, y, band=0.05, lo=0.05, hi=0.95)
    assert info.rise_time_s == rise_time_s(T_STEP, y, lo=0.05, hi=0.95)
    assert info.overshoot_pct == overshoot_pct(T_STEP, y)
    assert info.settling_time_s == settling_time_s(T_STEP, y, band=0.05)
    assert info.y0 == y[0] and info.y_final == y[-1]


def test_hand_computed_small_response() -> None:
    # y = 0, 0.5, 1.2, 0.95, 1.0: step 1, 10 % at t = 0.2, 90 % at 1 + 0.4/0.7
    t = np.array([0.0, 1.0, 2.0, 3.0, 4.0])
    y = np.array([0.0, 0.5, 1.2, 0.95, 1.0])
    assert rise_time_s(t, y) == pytest.approx(1.0 + 0.4 / 0.7 - 0.2, rel=1e-12)
    assert overshoot_pct(t, y) == pytest.approx(20.0, rel=1e-12)
    # last outside ±2 %: sample 3 (−0.05); enters −0.02 at 3 + 0.03/0.05 = 3.6
    assert settling_time_s(t, y) == pytest.approx(3.6, rel=1e-12)


def test_explicit_y0_and_y_final() -> None:
    t = np.array([0.0, 1.0, 2.0, 3.0])
    y = np.array([0.0, 1.0, 2.0, 2.0])
    # relative to y0=0, y_final=4: 10 % (0.4) at t=0.4, 90 % (3.6) never reached
    assert math.isnan(rise_time_s(t, y, y_final=4.0))
    assert rise_time_s(t, y, y_final=4.0, hi=0.5) == pytest.approx(2.0 - 0.4, rel=1e-12)
    # still 50 % away from 4 at the end: never settles
    assert math.isnan(settling_time_s(t, y, y_final=4.0))
    assert overshoot_pct(t, y, y0=1.0, y_final=1.5) == pytest.approx(100.0, rel=1e-12)


def test_already_settled_and_degenerate_steps() -> None:
    t = np.array([0.0, 1.0, 2.0])
    # no sample outside the band around y_final given explicitly: settled at t[0]
    assert settling_time_s(t, [1.0, 1.0, 1.0], y0=0.0, y_final=1.0) == 0.0
    # zero step size: undefined
    for f in (rise_time_s, overshoot_pct, settling_time_s):
        assert math.isnan(f(t, [1.0, 2.0, 1.0]))
    # non-finite sample: undefined
    assert math.isnan(rise_time_s(t, [0.0, np.nan, 1.0]))
    info = step_info(t, [1.0, 1.0, 1.0])
    assert math.isnan(info.rise_time_s) and math.isnan(info.settling_time_s)


@pytest.mark.parametrize(
    ("t", "y", "kwargs", "match"),
    [
        (np.zeros((3, 1)), np.zeros((3, 1)), {}, "1-D"),
        (np.arange(3.0), np.arange(4.0), {}, "same length"),
        (np.array([0.0]), np.array([1.0]), {}, "at least 2"),
        (np.array([0.0, 1.0, 1.0]), np.arange(3.0), {}, "strictly increasing"),
        (np.array([0.0, np.nan, 2.0]), np.arange(3.0), {}, "finite"),
        (np.arange(3.0), np.arange(3.0), {"y_final": np.inf}, "y_final"),
        (np.arange(3.0), np.arange(3.0), {"lo": 0.9, "hi": 0.1}, "lo < hi"),
        (np.arange(3.0), np.arange(3.0), {"band": 0.0}, "band"),
    ],
)
def test_step_bad_arguments_raise(
    t: np.ndarray, y: np.ndarray, kwargs: dict[str, Any], match: str
) -> None:
    with pytest.raises(ValueError, match=match):
        step_info(t, y, **kwargs)
