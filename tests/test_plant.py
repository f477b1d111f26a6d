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
