"""Plant checks against closed-form solutions."""
import math
import os

import numpy as np
import pytest

from annmpc.control.mpc import FSMPC
from annmpc.physics.conditions import get_condition
from annmpc.physics.discrete import zoh
from annmpc.physics.loads import RL, OpenCircuit, Rectifier, Resistive
from annmpc.physics.params import SystemParams
from annmpc.physics.plant import LinearPlant, RectifierPlant, make_plant
from annmpc.physics.simulate import run, summary
from annmpc.physics.vectors import clarke, inverse_clarke, voltage_vectors


def test_vector_table():
    V = voltage_vectors(600.0)
    assert V[0] == pytest.approx(400.0)                      # 100 -> 2/3 Vdc on alpha
    assert abs(V[6]) < 1e-12                                 # 111 is the zero vector
    assert np.allclose(np.abs(V[:6]), 400.0)
    assert np.allclose(np.angle(V[:6], deg=True) % 360, [0, 60, 120, 180, 240, 300])
    xa, xb, xc = inverse_clarke(clarke(3.0, -1.0, -2.0))
    assert (xa, xb, xc) == pytest.approx((3.0, -1.0, -2.0))


def test_zoh_matches_scalar_closed_form():
    a, b, h = -3.0, 2.0, 0.1
    Ad, Bd = zoh(np.array([[a]]), np.array([[b]]), h)
    assert Ad[0, 0] == pytest.approx(math.exp(a * h))
    assert Bd[0, 0] == pytest.approx(b / a * (math.exp(a * h) - 1))


def test_open_circuit_lc_step_response():
    """From rest with a constant vector V: vc = V(1 - cos w0 t), if = V sqrt(C/L) sin w0 t."""
    p = SystemParams(Ts=25e-6, L=2e-3, C=40e-6)
    plant = LinearPlant(p, OpenCircuit(), n_sub=10)
    V = voltage_vectors(p.Vdc)[1]
    w0 = 1 / math.sqrt(p.L * p.C)
    t, vc, i_f = [], [], []
    for k in range(400):
        a, b, _ = plant.advance(V)
        t.append((k + np.arange(1, 11) / 10) * p.Ts)
        vc.append(b)
        i_f.append(a)
    t, vc, i_f = np.concatenate(t), np.concatenate(vc), np.concatenate(i_f)
    assert np.max(np.abs(vc - V * (1 - np.cos(w0 * t)))) < 1e-9 * abs(V)
    assert np.max(np.abs(i_f - V * math.sqrt(p.C / p.L) * np.sin(w0 * t))) < 1e-9 * abs(V)


def _steady_sine_response(p, load, n_cycles=12):
    """Drive with a finely sampled 50 Hz voltage and return the complex phasors of vc and io."""
    plant = LinearPlant(p, load, n_sub=1)
    U = 300.0
    N = int(round(n_cycles / (p.f * p.Ts)))
    vc, io = np.empty(N, complex), np.empty(N, complex)
    for k in range(N):
        # ZOH of the sine is centred half a period late: compensate so the comparison is exact to O((w Ts)^2)
        plant.advance(U * np.exp(1j * p.omega * (k + 0.5) * p.Ts))
        _, vc[k], io[k] = plant.measure()
    t = (np.arange(N) + 1) * p.Ts
    last = slice(N - int(round(1 / (p.f * p.Ts))), N)
    ph = lambda x: np.mean(x[last] * np.exp(-1j * p.omega * t[last])) / U
    return ph(vc), ph(io)


@pytest.mark.parametrize("load", [Resistive(10.0), Resistive(1000.0), RL(100.0, 10e-3), RL(5.0, 2e-3)])
def test_linear_steady_state_matches_phasor(load):
    p = SystemParams(Ts=2e-6, L=2e-3, C=40e-6, R_f=0.05)
    w = p.omega
    Z = load.R if isinstance(load, Resistive) else load.R + 1j * w * load.L_load
    Zp = 1 / (1 / Z + 1j * w * p.C)
    H_vc = Zp / (p.R_f + 1j * w * p.L + Zp)
    vc, io = _steady_sine_response(p, load)
    assert vc == pytest.approx(H_vc, rel=2e-4)
    assert io == pytest.approx(H_vc / Z, rel=2e-4)


def test_waveform_has_ten_points_per_period():
    c = get_condition("S1")
    res = run(c.params, c.load, FSMPC(c.params), 0.03)
    assert len(res.t_fine) == 10 * len(res.t) + 1
    assert np.allclose(np.diff(res.t_fine), c.params.Ts / 10)


class Replay:
    def __init__(self, seq):
        self.seq = seq

    def reset(self):
        self.k = 0

    def step(self, x):
        self.k += 1
        return int(self.seq[self.k - 1])


@pytest.mark.parametrize("case", ["S33", "S49"])
def test_rectifier_converges_in_the_substep(case):
    """Halving the substep changes THD by < 2 % relative for the same switching sequence.

    (In closed loop FS-MPC is discontinuous: any perturbation reorders its switching, so the
    plant's convergence is shown on a fixed sequence recorded from a closed-loop run.)"""
    c = get_condition(case)
    ref = run(c.params, c.load, FSMPC(c.params), 0.12, n_sub=20)
    thd = {ns: summary(run(c.params, c.load, Replay(ref.applied), 0.12, n_sub=ns))["thd_percent"] for ns in (10, 20, 40)}
    assert abs(thd[20] - thd[10]) / thd[20] < 0.02
    assert abs(thd[40] - thd[20]) / thd[40] < 0.02
    assert thd[20] > 0.1                         # the bridge does distort the voltage


def test_rectifier_dc_side_and_conduction():
    """Fed by a stiff balanced sine, an ideal bridge charges C_nl near the line-line peak and
    draws currents that sum to zero and conduct in pulses."""
    p = SystemParams(Ts=20e-6, L=2e-3, C=40e-6, Vref=200.0)
    ld = Rectifier(R_nl=1e3, C_nl=1e-3, R_s=0.05, L_s=50e-6)
    plant = RectifierPlant(p, ld, n_sub=10)
    plant.x[2:4] = [200.0, 0.0]
    vmax = []
    for k in range(5000):
        # hold vc on a rotating sine by driving if so the capacitor follows: simplest is to overwrite vc
        vc = 200.0 * np.exp(1j * p.omega * k * p.Ts)
        plant.x[2:4] = [vc.real, vc.imag]
        plant.x[0:2] = 0.0
        plant.advance(0j)
        assert abs(plant.x[4:7].sum()) < 1e-9
        vmax.append(plant.x[7])
    vll_peak = 200.0 * math.sqrt(3)
    assert 0.9 * vll_peak < vmax[-1] < vll_peak
    assert min(plant.x[4:7]) <= 0 <= max(plant.x[4:7])


def test_make_plant_dispatch():
    p = SystemParams()
    assert isinstance(make_plant(p, Resistive(5.0)), LinearPlant)
    assert isinstance(make_plant(p, Rectifier(60.0, 300e-6)), RectifierPlant)


def test_load_step_switches_the_load_and_keeps_the_filter_state():
    """Before the step the run equals an open-circuit run; after it, the filter state carries over
    into the resistive plant (the same vectors applied give the resistive plant's exact ZOH)."""
    from annmpc.control.mpc import FSMPC as _FSMPC
    p = SystemParams(Ts=25e-6)
    a = run(p, OpenCircuit(), _FSMPC(p), 0.03)
    b = run(p, OpenCircuit(), _FSMPC(p), 0.03, load_steps=((0.015, Resistive(20.0)),))
    k = int(np.ceil(0.015 / p.Ts - 1e-9))
    assert np.array_equal(a.inputs[:k], b.inputs[:k])               # the step acts from sample k on
    assert np.array_equal(a.inputs[k, :4], b.inputs[k, :4]) and np.any(b.inputs[k, 4:6] != 0)
    assert np.all(b.inputs[:k, 4:6] == 0) and np.any(b.inputs[k + 1:, 4:6] != 0)   # io appears
    # replay the stepped run's vectors on a resistive plant started from the state at the step
    lp = LinearPlant(p, Resistive(20.0))
    lp.set_filter_state(complex(*b.inputs[k, 0:2]), complex(*b.inputs[k, 2:4]))
    from annmpc.physics.vectors import voltage_vectors
    V = voltage_vectors(p.Vdc)
    for j in range(k, k + 50):
        i_f, v_c, i_o = lp.measure()
        assert np.allclose([i_f.real, i_f.imag, v_c.real, v_c.imag, i_o.real, i_o.imag], b.inputs[j, :6])
        lp.advance(V[b.applied[j]])


def test_expm_is_scipys_bit_for_bit(monkeypatch):
    """The exponential that skips the scipy.linalg import gives scipy.linalg.expm's exact bits on
    every matrix the plants and the MPC discretise, on random ones over a wide range of norms
    (every Pade order and scaling), and on the triangular/diagonal cases it hands to scipy."""
    import scipy.linalg

    from annmpc.physics import discrete
    seen = []
    real = discrete.expm
    monkeypatch.setattr(discrete, "expm", lambda a: seen.append(np.array(a)) or real(a))
    p = SystemParams()
    for load in (OpenCircuit(), Resistive(10.0), RL(10.0, 10e-3), Rectifier(60.0, 470e-6)):
        plant = make_plant(p, load)
        for _ in range(40):                       # the rectifier discretises its modes lazily
            plant.advance(voltage_vectors(p.Vdc)[1])
    FSMPC(p)
    assert len(seen) >= 5
    rng = np.random.default_rng(7)
    seen += [rng.standard_normal((n, n)) * scale for n in range(2, 7)
             for scale in (1e-4, 1e-2, 0.3, 1.0, 3.0, 30.0) for _ in range(3)]
    seen += [np.triu(rng.standard_normal((4, 4))), np.diag([1.0, -2.0, 3.0]), np.array([[0.5]])]
    for a in seen:
        assert np.array_equal(real(a), scipy.linalg.expm(a)), a


def test_the_plant_does_not_import_scipy_linalg(tmp_path):
    """What keeps `annmpc simulate` quick: building and running a plant leaves the 0.2 s
    scipy.linalg package, and scipy's own __init__, unimported (a behaviour check, not a
    timing); the version read from scipy's version.py is scipy.__version__'s; the exponentials
    computed that way, in a process that never imported scipy.linalg, are scipy.linalg.expm's
    bits (the in-process test above would reuse an already imported scipy.linalg)."""
    import subprocess
    import sys

    import scipy
    import scipy.linalg

    from annmpc.physics import discrete
    folder, version = discrete._scipy_dir()
    assert (folder, version) == (os.path.dirname(scipy.__file__), discrete._version_tuple(scipy.__version__))
    if version < discrete._KERNEL_MIN_SCIPY:
        pytest.skip(f"scipy {scipy.__version__}: the expm shortcut is off, scipy.linalg.expm is used")
    rng = np.random.default_rng(3)
    mats = [rng.standard_normal((n, n)) * s for n in (2, 3, 4, 5) for s in (1e-3, 0.5, 4.0, 40.0)]
    np.save(tmp_path / "in.npy", np.array(mats, dtype=object), allow_pickle=True)
    code = ("import sys\n"
            "import numpy as np\n"
            "from annmpc.physics.params import SystemParams\n"
            "from annmpc.physics.loads import Resistive\n"
            "from annmpc.physics.plant import make_plant\n"
            "from annmpc.physics import discrete\n"
            "from annmpc.control.mpc import FSMPC\n"
            "pl = make_plant(SystemParams(), Resistive(10.0)); FSMPC(SystemParams()); pl.advance(100.0)\n"
            f"mats = np.load({str(tmp_path / 'in.npy')!r}, allow_pickle=True)\n"
            f"np.save({str(tmp_path / 'out.npy')!r}, np.array([discrete.expm(m) for m in mats], dtype=object),"
            " allow_pickle=True)\n"
            "print(discrete._kernel() is not None, 'scipy.linalg' in sys.modules, 'scipy' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["True", "False", "False"]
    got = np.load(tmp_path / "out.npy", allow_pickle=True)
    for a, e in zip(mats, got):
        assert np.array_equal(e, scipy.linalg.expm(a)), a


# --------------------------------------------------------------------------- #
# rectifier physics against closed forms and conservation laws
# --------------------------------------------------------------------------- #
# Helpers read the plant's real state vector [if_a, if_b, vc_a, vc_b, i_a, i_b, i_c, v_d] (the
# RectifierPlant docstring). An "ideal source" holds the filter capacitor on a prescribed voltage
# (C = 0.1 F, if = io and vi = vc at the start of each step, so vc' = if' = 0 there) and steps the
# bridge one substep per advance (n_sub = 1): every returned row is one substep boundary.

def _phases(x):
    """(vc_abc, i_abc, v_d) of plant states (rows of [if_a, if_b, vc_a, vc_b, i_a, i_b, i_c, v_d])."""
    x = np.atleast_2d(x)
    return np.stack(inverse_clarke(x[:, 2] + 1j * x[:, 3]), axis=1), x[:, 4:7], x[:, 7]


def _hold_source(plant, vc_abc):
    """Put the filter capacitor at phase voltages vc_abc (sum 0) with if = io; return vi = vc."""
    vc = complex(clarke(*vc_abc))
    io = complex(clarke(*plant.x[4:7]))
    plant.x[0:4] = [io.real, io.imag, vc.real, vc.imag]
    return vc


def _ideal_source_run(load, Vp, cycles, *, Ts=5e-6, f=50.0, vd0=0.0):
    """States at every substep of a bridge fed by the balanced sine Vp cos(w t - k 2 pi/3),
    sampled at each substep's midpoint (ZOH error O((w Ts)^2))."""
    p = SystemParams(Ts=Ts, L=1.0, C=0.1, Vref=Vp, f=f)
    plant = RectifierPlant(p, load, n_sub=1)
    plant.x[7] = vd0
    n = int(round(cycles / (f * Ts)))
    X = np.empty((n + 1, 8))
    X[0] = plant.x
    w = 2 * math.pi * f
    for k in range(n):
        th = w * (k + 0.5) * Ts
        plant.advance(_hold_source(plant, Vp * np.cos(th - np.arange(3) * 2 * math.pi / 3)))
        X[k + 1] = plant.x
    return X, int(round(1 / (f * Ts)))


def _trapz(y, dt):
    return float(np.sum(0.5 * (y[1:] + y[:-1])) * dt)


# Forward voltages derived by hand for three cases (R_s = 1 ohm so R_s i is 10 V where a current
# flows). Pair: all blocked, the path a-upper / c-lower sees va - vc - v_d. Third phase with a and b
# conducting a loop current I: 2 L_s di/dt = va - vb - 2 R_s I - v_d, so the upper rail is
# v_p = va - R_s I - L_s di/dt = (va + vb + v_d)/2 and the lower v_n = (va + vb - v_d)/2 (R_s
# cancels); c's upper diode sees vc - v_p, its lower one v_n - vc.
_DIODE_CASES = {
    #          vc_abc                 i_abc           v_d at zero forward voltage, phase, sign
    "pair": ((250.0, -50.0, -200.0), (0.0, 0.0, 0.0), 450.0, 0, +1),    # F = 450 - v_d
    "upper": ((250.0, -300.0, 50.0), (10.0, -10.0, 0.0), 150.0, 2, +1),  # F = 75 - v_d/2
    "lower": ((300.0, -250.0, -50.0), (10.0, -10.0, 0.0), 150.0, 2, -1),  # F = 75 - v_d/2
}


@pytest.mark.parametrize("case", sorted(_DIODE_CASES))
@pytest.mark.parametrize("forward", [0.5, 0.05, -0.05, -0.5])
def test_rectifier_diode_conducts_exactly_when_forward_biased(case, forward):
    """A blocked diode starts to conduct in the next substep iff its forward voltage is > 0 (no
    hidden drop): +0.05 V is enough, -0.05 V is not. One 1 us substep, stiff source, C_nl = 1 F,
    L_s = 0.1 H: nothing moves by more than microvolts within it."""
    vc_abc, i_abc, vd_zero, k, sign = _DIODE_CASES[case]
    ld = Rectifier(R_nl=100.0, C_nl=1.0, R_s=1.0, L_s=0.1)
    plant = RectifierPlant(SystemParams(Ts=1e-6, L=1.0, C=0.1), ld, n_sub=1)
    plant.x[4:7] = i_abc
    plant.x[7] = vd_zero - forward * (1.0 if case == "pair" else 2.0)
    assert (vc_abc[0] - vc_abc[2] - plant.x[7] if case == "pair" else
            (vc_abc[2] - (vc_abc[0] + vc_abc[1] + plant.x[7]) / 2 if sign > 0
             else (vc_abc[0] + vc_abc[1] - plant.x[7]) / 2 - vc_abc[2])) == pytest.approx(forward)
    plant.advance(_hold_source(plant, vc_abc))
    i = plant.x[4:7]
    if case == "pair":
        if forward > 0:
            assert i[0] > 0 and i[2] < 0 and i[1] == 0.0
        else:
            assert np.all(i == 0.0)
    else:
        assert i[0] > 9.9 and i[1] < -9.9                         # the loop keeps conducting
        assert (np.sign(i[k]) == sign) if forward > 0 else (i[k] == 0.0)
    assert abs(i.sum()) < 1e-9


def test_rectifier_without_load_charges_to_the_line_line_peak():
    """Ideal diodes, no load (R_nl = 1 Gohm): a capacitor precharged 1 V below the line-line peak
    sqrt(3) Vp charges up to it and no further (R_s = 1 ohm damps the L_s overshoot; the approach
    is from below and slows as the conduction window closes)."""
    Vp = 200.0
    peak = math.sqrt(3) * Vp
    X, n1 = _ideal_source_run(Rectifier(R_nl=1e9, C_nl=100e-6, R_s=1.0, L_s=100e-6), Vp, 3, vd0=peak - 1.0)
    vd = X[:, 7]
    assert peak - 0.05 < vd[-1] <= peak + 1e-3
    assert np.max(vd) <= peak + 1e-3                              # never above the peak
    assert vd[n1] > peak - 0.1                                     # most of the volt in the first cycle


def test_rectifier_six_pulse_continuous_conduction_closed_form():
    """Stiff sine (phase peak Vp), R_s = 0, omega L_s = 0.1 R_nl: 2 or 3 diodes always conduct.
    Volt-second balance of each rail (diode commutation starts at the natural crossing, so every
    commutation loses L_s x (DC current when it starts) against the ideal max/min phase voltage)
    gives mean v_d = 3 sqrt(3)/pi Vp - 3 omega L_s I_c / pi, exactly, I_c the DC current at the
    start of a commutation: the classic six-pulse result with I_c for the constant I_d. With a
    capacitive DC side the current ripples, so the classic formula with I_d = mean v_d / R_nl is
    off by 3 omega L_s |I_c - I_d| / pi <= 3 omega L_s ptp(i_p) / pi."""
    Vp, f = 200.0, 50.0
    w = 2 * math.pi * f
    R = 10.0
    ld = Rectifier(R_nl=R, C_nl=200e-6, R_s=0.0, L_s=0.1 * R / w)
    X, n1 = _ideal_source_run(ld, Vp, 3, f=f)
    last = X[-n1 - 1:]                                             # the third period, steady
    _, i, vd = _phases(last)
    n_cond = np.count_nonzero(i, axis=1)
    assert set(n_cond) == {2, 3}                                   # continuous conduction
    ip = np.maximum(i, 0.0).sum(axis=1)                            # DC current into the bridge
    starts = np.flatnonzero((n_cond[1:] == 3) & (n_cond[:-1] == 2)) + 1
    assert len(starts) == 6                                        # six commutations per period
    vc = _phases(last)[0]
    for j in starts:                     # each starts at the natural crossing, within one substep
        k_in = int(np.flatnonzero((i[j] != 0) & (i[j - 1] == 0))[0])
        k_out = int(np.flatnonzero((np.sign(i[j]) == np.sign(i[j, k_in])) & (np.arange(3) != k_in))[0])
        assert abs(vc[j, k_in] - vc[j, k_out]) < math.sqrt(3) * w * Vp * 5e-6
    mean_vd = _trapz(vd, 1.0) / n1
    Vdo = 3 * math.sqrt(3) / math.pi * Vp
    k_drop = 3 * w * ld.L_s / math.pi
    assert mean_vd == pytest.approx(Vdo - k_drop * np.mean(ip[starts]), rel=1e-5)
    assert abs(mean_vd - (Vdo - k_drop * mean_vd / R)) <= k_drop * np.ptp(ip)


@pytest.fixture(scope="module")
def closed_loop_rectifier():
    """S33 (Vref 250 V, R_nl 60 ohm || 3 mF, R_s 0.1 ohm, L_s 100 uH) in closed loop with FS-MPC
    for 3 cycles from rest, the plant's state recorded at every one of its 20 substeps per Ts
    (the same plant stepped at Ts/20 with n_sub = 1: the same substeps and mode decisions)."""
    c = get_condition("S33")
    p, ld = c.params, c.load
    ns = 20
    plant = RectifierPlant(p.with_(Ts=p.Ts / ns), ld, n_sub=1)
    ctrl = FSMPC(p)
    ctrl.reset()
    V = voltage_vectors(p.Vdc)
    N = int(round(3 / (p.f * p.Ts)))
    X = np.empty((N * ns + 1, 8))
    X[0] = plant.x
    for k in range(N):
        i_f, v_c, i_o = plant.measure()
        vr = p.Vref * np.exp(1j * p.omega * k * p.Ts)
        u = ctrl.step(np.array([i_f.real, i_f.imag, v_c.real, v_c.imag, i_o.real, i_o.imag, vr.real, vr.imag]))
        for j in range(ns):
            plant.advance(V[u])
            X[k * ns + j + 1] = plant.x
    return p, ld, X, int(round(1 / (p.f * p.Ts))) * ns, p.Ts / ns


def test_rectifier_dc_charge_balance(closed_loop_rectifier):
    """C_nl v_d' = i_p - v_d / R_nl: over the last two periods, C_nl dv_d = integral of the DC
    current into the bridge (the sum of the positive line currents: upper diodes) minus that of
    v_d / R_nl (both ~0.28 As; the capacitor is not quite settled, tau = 0.18 s, so the small
    C_nl dv_d is kept rather than assumed 0). The plant's only approximation, the clamp of
    reversed currents, is first order in the substep: 1e-6 of the charge here, 1e-4 allowed."""
    p, ld, X, n1, h = closed_loop_rectifier
    _, i, vd = _phases(X[-2 * n1 - 1:])
    q_in = _trapz(np.maximum(i, 0.0).sum(axis=1), h)
    q_load = _trapz(vd / ld.R_nl, h)
    assert q_in > 0.2
    assert ld.C_nl * (vd[-1] - vd[0]) == pytest.approx(q_in - q_load, abs=1e-4 * q_in)
    assert np.all(np.abs(i.sum(axis=1)) < 1e-9)


def test_rectifier_energy_balance(closed_loop_rectifier):
    """Lossless ideal diodes: over the last two periods the energy delivered at the filter
    capacitor, integral of sum_k vc_k i_k, equals the R_s losses + the integral of v_d^2 / R_nl +
    the change of the energy stored in L_s (sum 1/2 L_s i_k^2) and C_nl (1/2 C_nl v_d^2). The
    R_s losses are 0.8 % of the energy, 75x the tolerance."""
    p, ld, X, n1, h = closed_loop_rectifier
    vc, i, vd = _phases(X[-2 * n1 - 1:])
    e_in = _trapz(np.sum(vc * i, axis=1), h)
    e_rs = _trapz(ld.R_s * np.sum(i ** 2, axis=1), h)
    e_load = _trapz(vd ** 2 / ld.R_nl, h)
    d_stored = 0.5 * ld.L_s * (np.sum(i[-1] ** 2) - np.sum(i[0] ** 2)) + 0.5 * ld.C_nl * (vd[-1] ** 2 - vd[0] ** 2)
    assert e_rs > 0.005 * e_in                                      # R_s matters at this accuracy
    assert e_in == pytest.approx(e_rs + e_load + d_stored, rel=1e-4)
