"""Tests for annmpc.metrics on synthetic signals with closed-form answers.

Every expected value is computed analytically, not by re-running the code under
test, so each test fails if the corresponding definition (window, bins,
normalisation, settling convention) is changed.
"""

import math

import numpy as np
import pytest

from annmpc.physics.metrics import fundamental, fundamental_peak, settling_time_s, td_percent, thd_percent
from annmpc.physics.simulate import switching_frequency_hz
from annmpc.physics.vectors import SWITCH_STATES

F1 = 50.0
DT = 1e-6  # Ts/10 with Ts = 10 us
T_END = 0.12
W = 1e-3


def _grid(dt=DT, t_end=T_END, t0=0.0):
    n = int(round((t_end - t0) / dt)) + 1
    return t0 + np.arange(n) * dt


def _cos(t, amp, f, phi=0.0):
    return amp * np.cos(2 * np.pi * f * t + phi)


@pytest.fixture(scope="module")
def t():
    return _grid()


# --------------------------------------------------------------------------- #
# spectral metrics
# --------------------------------------------------------------------------- #
def test_pure_sine_has_zero_distortion(t):
    v = _cos(t, 230.0, F1, 0.4)
    assert thd_percent(t, v) < 1e-9
    assert td_percent(t, v) < 1e-9


def test_thd_of_5th_and_7th(t):
    v = _cos(t, 200.0, F1, 0.1) + _cos(t, 10.0, 5 * F1, 1.3) + _cos(t, 6.0, 7 * F1, -2.2)
    expected = 100.0 * math.sqrt(10.0**2 + 6.0**2) / 200.0
    assert thd_percent(t, v) == pytest.approx(expected, rel=1e-9)
    # no other content, so TD equals THD
    assert td_percent(t, v) == pytest.approx(expected, rel=1e-9)


def test_harmonic_above_fmax_only_in_td(t):
    v = _cos(t, 200.0, F1) + _cos(t, 5.0, 50 * F1, 0.7)  # 2500 Hz > fmax = 2 kHz
    assert thd_percent(t, v) < 1e-9
    assert td_percent(t, v) == pytest.approx(100.0 * 5.0 / 200.0, rel=1e-9)
    # raising fmax brings it into THD: shows the cut is at fmax, not elsewhere
    assert thd_percent(t, v, fmax=3000.0) == pytest.approx(2.5, rel=1e-9)


def test_fmax_is_inclusive_of_floor_harmonic(t):
    v = _cos(t, 200.0, F1) + _cos(t, 4.0, 40 * F1, 0.2)  # exactly 2000 Hz
    assert thd_percent(t, v) == pytest.approx(2.0, rel=1e-9)
    assert thd_percent(t, v, fmax=1999.0) < 1e-9


@pytest.mark.parametrize("f_ih", [75.0, 125.0, 975.0])
def test_interharmonic_only_in_td(t, f_ih):
    # bin-aligned in a 2-cycle (40 ms) window (k = f*0.04 integer) but not a multiple of f1
    v = _cos(t, 200.0, F1, 0.3) + _cos(t, 8.0, f_ih, 1.1)
    assert thd_percent(t, v) < 1e-9
    assert td_percent(t, v) == pytest.approx(4.0, rel=1e-9)


def test_switching_ripple_only_in_td(t):
    v = _cos(t, 200.0, F1) + _cos(t, 3.0, 10e3, 0.5)
    assert thd_percent(t, v) < 1e-9
    assert td_percent(t, v) == pytest.approx(1.5, rel=1e-9)


def test_dc_offset_ignored(t):
    base = _cos(t, 200.0, F1, 0.1) + _cos(t, 10.0, 5 * F1, 1.3) + _cos(t, 3.0, 10e3)
    shifted = base + 37.0
    assert thd_percent(t, shifted) == pytest.approx(thd_percent(t, base), rel=1e-9, abs=1e-12)
    assert td_percent(t, shifted) == pytest.approx(td_percent(t, base), rel=1e-9, abs=1e-12)
    assert td_percent(t, shifted) == pytest.approx(100 * math.hypot(10, 3) / 200, rel=1e-9)


def test_fundamental_peak_230(t):
    v = _cos(t, 230.0, F1, -0.9)
    assert fundamental_peak(t, v) == pytest.approx(230.0, rel=1e-12)


def test_fundamental_phasor_referenced_to_window_start(t):
    v = _cos(t, 230.0, F1, 0.3)
    expected = 230.0 * np.exp(1j * (2 * np.pi * F1 * 0.07 + 0.3))
    assert abs(fundamental(t, v) - expected) < 1e-9 * 230.0
    assert fundamental(t, v, t_start=0.0) == pytest.approx(230.0 * np.exp(0.3j), rel=1e-12)


def test_window_selection_ignores_outside_disturbance(t):
    v = _cos(t, 200.0, F1) + _cos(t, 10.0, 5 * F1)
    rng = np.random.default_rng(0)
    disturbed = v.copy()
    i0 = int(round(0.07 / DT))
    i1 = int(round(0.11 / DT))  # first sample after the 2-cycle window
    disturbed[:i0] += rng.normal(0, 50, i0)          # includes the sample just before t_start
    disturbed[i1:] += rng.normal(0, 50, t.size - i1)  # includes the sample at t_start + 40 ms
    assert thd_percent(t, disturbed) == thd_percent(t, v)
    assert td_percent(t, disturbed) == td_percent(t, v)
    assert fundamental_peak(t, disturbed) == fundamental_peak(t, v)
    # sanity: the same disturbance on the first / last window sample does change TD
    for k in (i0, i1 - 1):
        inside = v.copy()
        inside[k] += 50.0
        assert td_percent(t, inside) != td_percent(t, v)


def test_window_tolerates_float_noise_in_t_start(t):
    v = _cos(t, 200.0, F1) + _cos(t, 10.0, 5 * F1)
    ref = thd_percent(t, v)
    for ts in (0.07 + 0.4 * DT, 0.07 - 0.4 * DT, 0.07 * (1 + 1e-15)):
        assert thd_percent(t, v, t_start=ts) == ref


@pytest.mark.parametrize("dt, cycles", [(1e-4, 2), (0.02 / 199, 1)])  # even N=400, odd N=199
def test_td_equals_time_domain_rms_ratio(dt, cycles):
    # Parseval check incl. the Nyquist bin weighting: broadband noise reaches Nyquist
    t = _grid(dt=dt, t_end=0.2)
    rng = np.random.default_rng(1)
    v = _cos(t, 200.0, F1, 0.2) + 15.0 + rng.normal(0, 7.0, t.size)
    td = td_percent(t, v, cycles=cycles)
    i0 = int(round(0.07 / dt))
    n = int(round(cycles / F1 / dt))
    tw, vw = t[i0:i0 + n], v[i0:i0 + n]
    v1 = fundamental(t, v, cycles=cycles)
    resid = vw - vw.mean() - np.real(v1 * np.exp(1j * 2 * np.pi * F1 * (tw - tw[0])))
    expected = 100 * np.sqrt(np.mean(resid**2)) / (abs(v1) / math.sqrt(2))
    assert td == pytest.approx(expected, rel=1e-9)


def test_fmax_above_nyquist_is_clipped():
    dt = 1 / 2000.0  # Nyquist = 1 kHz, window N = 80, bin 40 = 1000 Hz = Nyquist
    t = _grid(dt=dt, t_end=0.2)
    v = _cos(t, 200.0, F1) + _cos(t, 10.0, 19 * F1, 0.4) + _cos(t, 6.0, 20 * F1)
    # 19th (950 Hz) counted, 20th (exactly at Nyquist) not; no error for fmax = 2 kHz
    assert thd_percent(t, v) == pytest.approx(5.0, rel=1e-9)
    assert thd_percent(t, v) == thd_percent(t, v, fmax=950.0)
    # TD includes the Nyquist component: sampled it is 6*(-1)^n, RMS 6 (not 6/sqrt2),
    # so in RMS terms TD = sqrt(10^2/2 + 6^2) / (200/sqrt2)
    assert td_percent(t, v) == pytest.approx(100 * math.sqrt(10**2 + 2 * 6**2) / 200, rel=1e-9)


# --------------------------------------------------------------------------- #
# settling time
# --------------------------------------------------------------------------- #
VREF = 100.0
THR = 0.05 * VREF


def test_settling_exponential():
    t = _grid(t_end=0.03)
    e0, tau = 100.0, 2e-3
    e = e0 * np.exp(-t / tau)
    # causal mean over [t-W, t]: e0*tau/W*exp(-t/tau)*(exp(W/tau)-1) = THR
    t_star = tau * math.log(e0 * tau * (math.exp(W / tau) - 1) / (W * THR))
    ts = settling_time_s(t, e, VREF)
    assert t_star <= ts <= t_star + DT + 1e-12
    # the END of the window, not its start: start convention would be ~t_star - W
    assert abs(ts - t_star) <= DT


def test_settling_step():
    t = _grid(t_end=0.03)
    k1, e1, e2 = 5000, 20.0, 1.0  # step at sample k1 (t1 = 5 ms); index-based, no float compare
    t1 = k1 * DT
    e = np.where(np.arange(t.size) < k1, e1, e2)
    # trapezoid puts the sampled step at t1 - dt/2; mean crosses THR at
    t_star = (t1 - DT / 2) + W * (e1 - THR) / (e1 - e2)
    ts = settling_time_s(t, e, VREF)
    assert abs(ts - t_star) <= DT


def test_settling_never_settles_returns_nan():
    t = _grid(t_end=0.03)
    assert math.isnan(settling_time_s(t, np.full(t.size, 2 * THR), VREF))
    # exactly at the threshold is not "below"
    assert math.isnan(settling_time_s(t, np.full(t.size, THR), VREF))
    # settled for a while, but the final window is above the threshold
    e = np.zeros(t.size)
    e[-100:] = 1000.0
    assert math.isnan(settling_time_s(t, e, VREF))


def test_settled_from_start_returns_first_full_window_end():
    t = _grid(t_end=0.53, t0=0.5)  # answer is an instant on the t axis
    ts = settling_time_s(t, np.full(t.size, 0.5 * THR), VREF)
    assert ts == pytest.approx(0.5 + W, abs=DT / 10)


def test_late_spike_moves_settling_after_spike():
    t = _grid(t_end=0.03)
    k = np.arange(t.size)
    k1, e1 = 5000, 20.0
    k2, kd, a = 20000, 500, 50.0  # spike of 50 V on samples [20 ms, 20.5 ms)
    t1, t2, d = k1 * DT, k2 * DT, kd * DT
    e = np.where(k < k1, e1, 0.0)
    e_spike = e + np.where((k >= k2) & (k < k2 + kd), a, 0.0)
    early = settling_time_s(t, e, VREF)
    assert abs(early - ((t1 - DT / 2) + W * (e1 - THR) / e1)) <= DT
    # spike edges sit at t2 - dt/2 and t2 + d - dt/2 (trapezoid); while the spike
    # leaves the window the mean is a*((t2 - dt/2 + d) - (t - W))/W
    t_star = (t2 - DT / 2) + d + W * (1 - THR / a)
    ts = settling_time_s(t, e_spike, VREF)
    assert ts > t2 + d
    assert abs(ts - t_star) <= DT


def test_settling_window_and_tol_parameters():
    t = _grid(t_end=0.03)
    k1, e1 = 5000, 20.0
    t1 = k1 * DT
    e = np.where(np.arange(t.size) < k1, e1, 0.0)
    ts = settling_time_s(t, e, VREF, window=2e-3, tol=0.1)
    assert abs(ts - ((t1 - DT / 2) + 2e-3 * (e1 - 10.0) / e1)) <= DT


# --------------------------------------------------------------------------- #
# validation
# --------------------------------------------------------------------------- #
def _sine_record(dt=DT, t_end=T_END):
    t = _grid(dt=dt, t_end=t_end)
    return t, _cos(t, 200.0, F1)


@pytest.mark.parametrize("func", [thd_percent, td_percent, fundamental_peak])
def test_uneven_t_raises(func):
    t, v = _sine_record()
    t = t.copy()
    t[5000] += 0.3 * DT
    with pytest.raises(ValueError, match="uniformly spaced"):
        func(t, v)


def test_uneven_t_raises_settling():
    t = _grid(t_end=0.01)
    t[100] += 0.3 * DT
    with pytest.raises(ValueError, match="uniformly spaced"):
        settling_time_s(t, np.zeros(t.size), VREF)


@pytest.mark.parametrize("func", [thd_percent, td_percent, fundamental_peak])
def test_too_short_record_raises(func):
    t, v = _sine_record(t_end=0.1)  # window needs up to 0.11 s
    with pytest.raises(ValueError, match="too short"):
        func(t, v)


def test_record_just_long_enough_is_accepted():
    t, v = _sine_record(t_end=0.11 - DT)  # last window sample is t = 0.11 - dt
    assert fundamental_peak(t, v) == pytest.approx(200.0, rel=1e-12)


def test_window_before_record_raises():
    t, v = _sine_record()
    with pytest.raises(ValueError, match="before the record"):
        thd_percent(t, v, t_start=-0.01)


@pytest.mark.parametrize("func", [thd_percent, td_percent, fundamental_peak])
def test_nan_in_window_raises(func):
    t, v = _sine_record()
    v = v.copy()
    v[int(0.09 / DT)] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        func(t, v)


def test_nan_outside_window_is_ignored():
    t, v = _sine_record()
    v = v.copy()
    v[10] = np.nan
    assert fundamental_peak(t, v) == pytest.approx(200.0, rel=1e-12)


def test_non_integer_window_raises():
    t, v = _sine_record(dt=3e-6)  # 40 ms / 3 us = 13333.33 samples
    with pytest.raises(ValueError, match="integer"):
        thd_percent(t, v)


def test_length_mismatch_and_too_few_samples_raise():
    t, v = _sine_record()
    with pytest.raises(ValueError, match="length mismatch"):
        thd_percent(t, v[:-1])
    with pytest.raises(ValueError, match="length mismatch"):
        settling_time_s(t, v[:-1], VREF)
    with pytest.raises(ValueError, match="at least 2"):
        td_percent(t[:1], v[:1])
    with pytest.raises(ValueError, match="at least 2"):
        settling_time_s(t[:1], np.abs(v[:1]), VREF)


@pytest.mark.parametrize(
    "kwargs, msg",
    [
        ({"f1": 0.0}, "f1"),
        ({"f1": -50.0}, "f1"),
        ({"cycles": 0}, "cycles"),
        ({"cycles": 1.5}, "cycles"),
        ({"fmax": 0.0}, "fmax"),
        ({"fmax": -1.0}, "fmax"),
        ({"fmax": 60.0}, "no harmonic"),
    ],
)
def test_bad_parameters_raise(kwargs, msg):
    t, v = _sine_record()
    with pytest.raises(ValueError, match=msg):
        thd_percent(t, v, **kwargs)


@pytest.mark.parametrize(
    "kwargs, msg",
    [
        ({"vref_amp": 0.0}, "vref_amp"),
        ({"window": -1e-3}, "window"),
        ({"tol": 0.0}, "tol"),
    ],
)
def test_bad_settling_parameters_raise(kwargs, msg):
    t = _grid(t_end=0.01)
    args = {"vref_amp": VREF, **kwargs}
    with pytest.raises(ValueError, match=msg):
        settling_time_s(t, np.zeros(t.size), **args)


def test_settling_record_shorter_than_window_raises():
    t = _grid(t_end=0.5e-3)
    with pytest.raises(ValueError, match="too short"):
        settling_time_s(t, np.zeros(t.size), VREF)


def test_settling_nan_or_negative_error_raises():
    t = _grid(t_end=0.01)
    e = np.zeros(t.size)
    e[50] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        settling_time_s(t, e, VREF)
    e[50] = -1.0
    with pytest.raises(ValueError, match="non-negative"):
        settling_time_s(t, e, VREF)


# --------------------------------------------------------------------------- #
# switching frequency (physics.simulate.switching_frequency_hz)
# --------------------------------------------------------------------------- #
# Its definition: leg transitions per leg, per second, over 2 (one on-off cycle of a device per
# switching period). A leg toggled at every sample is a square wave of period 2 Ts: 1/(2 Ts).
# Each sequence below has 2r+1 (or 6r+1) samples, i.e. 2r (6r) transitions, over exactly 2r Ts
# (6r Ts), so the expected frequencies hold with no end effect.
TS_SW = 50e-6


def _vec(bits):
    return SWITCH_STATES.index(tuple(bits))


@pytest.mark.parametrize("a, b, f_expected", [
    ((1, 0, 0), (1, 1, 1), 2 / 3 / (2 * TS_SW)),   # 100 <-> 111: legs b, c square waves, a idle
    ((1, 1, 1), (1, 1, 0), 1 / 3 / (2 * TS_SW)),   # 111 <-> 110: leg c only
    ((1, 0, 0), (0, 1, 1), 1 / (2 * TS_SW)),       # 100 <-> 011: all three legs
    ((1, 0, 1), (1, 0, 1), 0.0),                   # never switches
], ids=["100-111", "111-110", "100-011", "101-101"])
def test_switching_frequency_of_alternating_vectors(a, b, f_expected):
    r = 500
    seq = np.array([_vec(a), _vec(b)] * r + [_vec(a)])
    assert switching_frequency_hz(seq, 2 * r * TS_SW) == pytest.approx(f_expected, rel=1e-12, abs=1e-9)


def test_switching_frequency_of_six_step():
    """100 110 010 011 001 101 (one leg per step, one sample per vector): every device is on for
    3 Ts and off for 3 Ts, a square wave of period 6 Ts."""
    r = 200
    seq = np.array([0, 1, 2, 3, 4, 5] * r + [0])
    assert [SWITCH_STATES[k] for k in range(6)] == [(1, 0, 0), (1, 1, 0), (0, 1, 0), (0, 1, 1), (0, 0, 1), (1, 0, 1)]
    assert switching_frequency_hz(seq, 6 * r * TS_SW) == pytest.approx(1 / (6 * TS_SW), rel=1e-12)


def test_switching_frequency_counts_each_leg_transition_once():
    """Three transitions over 1 s: 111 -> 100 (2 legs), 100 -> 011 (3 legs), 011 -> 011 (none),
    011 -> 111 (1 leg): 6 leg transitions / 3 legs / 2 = 1 Hz; no duration gives nan."""
    seq = np.array([_vec((1, 1, 1)), _vec((1, 0, 0)), _vec((0, 1, 1)), _vec((0, 1, 1)), _vec((1, 1, 1))])
    assert switching_frequency_hz(seq, 1.0) == pytest.approx(1.0, rel=1e-12)
    assert switching_frequency_hz(seq, 0.5) == pytest.approx(2.0, rel=1e-12)
    assert math.isnan(switching_frequency_hz(seq, 0.0))
