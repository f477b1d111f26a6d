"""Closed-loop simulation: plant + controller, sample by sample.

At each sampling instant k (t = k Ts) the controller receives the 8 measurements in the order of README
"Conventions" and returns a vector index; the plant applies that vector from k on (or from k+1 with
``computation_delay``, as on a DSP that finishes its computation within the period).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .loads import Load
from .params import SystemParams
from .plant import make_plant
from .vectors import ZERO_VECTOR, voltage_vectors

INPUT_NAMES = ("if_alpha", "if_beta", "vc_alpha", "vc_beta", "io_alpha", "io_beta",
               "vref_alpha", "vref_beta")


def reference(params: SystemParams, t):
    """Complex reference vref(t) for the chosen rotation (see config.ROTATIONS)."""
    w = params.omega * np.asarray(t, dtype=float)
    if params.rotation == "positive":
        return params.Vref * np.exp(1j * w)
    return params.Vref * (np.sin(w) + 1j * np.cos(w))


def n_samples(params: SystemParams, t_end: float) -> int:
    """Samples k = 0..N-1 with k Ts <= t_end (the published data's convention: N = floor + 1)."""
    return int(math.floor(t_end / params.Ts + 1e-9)) + 1


@dataclass
class SimResult:
    params: SystemParams
    load: Load
    t: np.ndarray            # (N,) sampling instants
    inputs: np.ndarray       # (N, 8) what the controller saw
    decisions: np.ndarray    # (N,) chosen vector index
    applied: np.ndarray      # (N,) vector applied over [t_k, t_k + Ts)
    t_fine: np.ndarray       # (N*n_sub + 1,) waveform instants
    if_fine: np.ndarray      # complex
    vc_fine: np.ndarray      # complex
    io_fine: np.ndarray      # complex
    extra: dict = field(default_factory=dict)

    @property
    def vref_fine(self):
        return reference(self.params, self.t_fine)

    def phase(self, quantity: str = "vc"):
        """Phase a, b, c waveforms of 'vc', 'if', 'io' or 'vref' (fine grid)."""
        from .vectors import inverse_clarke
        x = {"vc": self.vc_fine, "if": self.if_fine, "io": self.io_fine, "vref": self.vref_fine}[quantity]
        return np.stack(inverse_clarke(x))


def run(params: SystemParams, load: Load, controller, t_end: float = 0.14, *,
        computation_delay: bool = False, n_sub: int | None = None, measure=None,
        progress=None, load_steps=()) -> SimResult:
    """Simulate ``t_end`` seconds. ``measure`` (optional) maps the true 8-vector to what the
    controller sees (ADC quantisation etc.); ``progress`` is an optional callable(k, N).
    ``load_steps``: ((t, load), ...) switches the load at the first sampling instant >= t (the
    filter state carries over; the new load starts at rest, see ``set_filter_state``); every
    plant of a stepped run uses the finest substep count of its loads."""
    steps = sorted(((float(t), ld) for t, ld in load_steps), key=lambda s: s[0])
    if steps and n_sub is None:
        n_sub = max(make_plant(params, ld).n_sub for ld in [load] + [ld for _t, ld in steps])
    plant = make_plant(params, load, n_sub)
    controller.reset()
    V = voltage_vectors(params.Vdc)
    N = n_samples(params, t_end)
    ns = plant.n_sub
    t = np.arange(N) * params.Ts
    vref = reference(params, t)
    vref_re, vref_im = vref.real.tolist(), vref.imag.tolist()      # Python floats: quicker per step
    inputs = np.empty((N, 8))
    decisions = np.empty(N, dtype=np.int64)
    applied = np.empty(N, dtype=np.int64)
    if_f = np.empty(N * ns + 1, dtype=complex)
    vc_f = np.empty_like(if_f)
    io_f = np.empty_like(if_f)
    i0, v0, o0 = plant.measure()
    if_f[0], vc_f[0], io_f[0] = i0, v0, o0
    pending = ZERO_VECTOR
    step_k = [int(math.ceil(t / params.Ts - 1e-9)) for t, _ld in steps]
    for k in range(N):
        while step_k and k >= step_k[0]:
            i_f, v_c, _ = plant.measure()
            plant = make_plant(params, steps[len(steps) - len(step_k)][1], n_sub)
            plant.set_filter_state(i_f, v_c)
            step_k.pop(0)
        i_f, v_c, i_o = plant.measure()
        inputs[k] = (i_f.real, i_f.imag, v_c.real, v_c.imag, i_o.real, i_o.imag, vref_re[k], vref_im[k])
        x = inputs[k]
        seen = x if measure is None else measure(x)
        u = controller.step(seen)
        decisions[k] = u
        if computation_delay:
            u, pending = pending, u
        applied[k] = u
        a, b, c = plant.advance(V[u])
        j = k * ns + 1
        if_f[j:j + ns], vc_f[j:j + ns], io_f[j:j + ns] = a, b, c
        if progress is not None:
            progress(k, N)
    t_fine = np.arange(N * ns + 1) * (params.Ts / ns)
    return SimResult(params, load, t, inputs, decisions, applied, t_fine, if_f, vc_f, io_f)


def switching_frequency_hz(applied: np.ndarray, duration: float) -> float:
    """Average device switching frequency: leg transitions per leg, per second, over 2
    (one on-off cycle per device per switching period)."""
    from .vectors import SWITCH_STATES
    s = np.asarray(SWITCH_STATES)[np.asarray(applied)]
    toggles = int(np.abs(np.diff(s, axis=0)).sum())
    return float(toggles) / 3.0 / 2.0 / duration if duration > 0 else float("nan")


def cycle_grid(t, x, f1: float):
    """Resample a uniformly sampled waveform onto a grid with an even, integer number of points
    per fundamental cycle (at least as fine as the original), by linear interpolation.

    Periods such as 30 or 33 us do not divide 20 ms, so no set of plant samples spans exactly an
    integer number of cycles; the DFT window of the THD needs one. The plant waveform is C1 (vc'
    is a current over C), so linear interpolation on a grid of a few us errs by millivolts.
    """
    t = np.asarray(t, dtype=float)
    dt = (t[-1] - t[0]) / (len(t) - 1)
    per_cycle = 2 * int(math.ceil(1.0 / (f1 * dt) / 2.0 - 1e-9))
    dtu = 1.0 / (f1 * per_cycle)
    tu = t[0] + np.arange(int(math.floor((t[-1] - t[0]) / dtu + 1e-9)) + 1) * dtu
    return tu, np.interp(tu, t, x)


def thd_windows(res: SimResult, *, thd_start: float = 0.07, windows: int = 1, cycles: int = 2,
                fmax: float = 2000.0) -> list:
    """``thd_percent`` of ``windows`` consecutive windows of ``cycles`` fundamental periods, the
    first starting at ``thd_start`` (windows = 1: the paper's single powergui window)."""
    from . import metrics
    p = res.params
    tu, va = cycle_grid(res.t_fine, res.vc_fine.real, p.f)
    return [metrics.thd_percent(tu, va, p.f, thd_start + w * cycles / p.f, cycles, fmax) for w in range(windows)]


def summary(res: SimResult, *, thd_start: float = 0.07, cycles: int = 2, fmax: float = 2000.0) -> dict:
    """The headline numbers of a run (metrics as README "Metrics" defines them)."""
    from . import metrics
    p = res.params
    tu, va = cycle_grid(res.t_fine, res.vc_fine.real, p.f)   # phase a = Re(vc)
    err = np.abs(res.vref_fine - res.vc_fine)
    return {
        "thd_percent": metrics.thd_percent(tu, va, p.f, thd_start, cycles, fmax),
        "td_percent": metrics.td_percent(tu, va, p.f, thd_start, cycles),
        "settling_time_s": metrics.settling_time_s(res.t_fine, err, p.Vref),
        "v1_peak_V": metrics.fundamental_peak(tu, va, p.f, thd_start, cycles),
        "vref_peak_V": p.Vref,
        "f_sw_avg_Hz": switching_frequency_hz(res.applied, res.t[-1] + p.Ts),
        "vector_counts": np.bincount(res.applied, minlength=7).tolist(),
    }
