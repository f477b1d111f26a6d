import dataclasses
import itertools

import numpy as np
import pytest

from annmpc.control.mpc import FSMPC, MPCModel, MPCOptions, costs, decide, io_estimate, label_features
from annmpc.errors import ConfigError
from annmpc.learn.paperdata import load_sample
from annmpc.physics.conditions import TRAINING, get_condition
from annmpc.physics.loads import OpenCircuit
from annmpc.physics.params import SystemParams
from annmpc.physics.plant import LinearPlant
from annmpc.physics.simulate import reference, run, switching_frequency_hz
from annmpc.physics.vectors import SWITCH_COUNTS, SWITCH_STATES, voltage_vectors


def test_reproduces_every_published_label(paper_dataset):
    cols = agree = 0
    for i in range(1, 71):
        X, _t, y = load_sample(paper_dataset, i)
        lab = label_features(X, TRAINING[f"T{i}"].params)
        cols += len(y)
        agree += int(np.sum(lab == y))
    assert (agree, cols) == (247820, 247820)


def test_model_constants_match_closed_form():
    """Undamped LC: Aq = [[cos, -sin/(w0 L)], [sin/(w0 C), cos]] with w0 = 1/sqrt(LC)."""
    p = SystemParams(L=2e-3, C=40e-6, Ts=30e-6)
    m = MPCModel.from_params(p)
    w0 = 1 / np.sqrt(p.L * p.C)
    c, s = np.cos(w0 * p.Ts), np.sin(w0 * p.Ts)
    assert (m.a11, m.a22) == pytest.approx((c, c), rel=1e-12)
    assert m.a12 == pytest.approx(-s / (w0 * p.L), rel=1e-12)
    assert m.a21 == pytest.approx(s / (w0 * p.C), rel=1e-12)
    assert m.b2 == pytest.approx(1 - c, rel=1e-9)       # vc response to a unit vi step
    assert m.d2 == pytest.approx(-s / (w0 * p.C), rel=1e-9)
    # the if row of the input matrix: integral_0^Ts e^(A t) dt B, A = [[0, -1/L], [1/C, 0]], B = [1/L, 0]
    # (vi) and [0, -1/C] (io): b1 = sin(w0 Ts) / (w0 L), d1 = 1 - cos(w0 Ts) (a load current drains the
    # capacitor, so the inductor current rises)
    assert m.b1 == pytest.approx(s / (w0 * p.L), rel=1e-9)
    assert m.d1 == pytest.approx(1 - c, rel=1e-9)
    assert m.d1 > 0 and m.b1 > 0 and m.c_over_ts == pytest.approx(p.C / p.Ts, rel=1e-15)


def _lc_matrices(L, C, R_f):
    """The continuous LC filter x' = A x + B vi + D io, x = [if, vc] (written out here, not taken
    from the code under test)."""
    return (np.array([[-R_f / L, -1.0 / L], [1.0 / C, 0.0]]), np.array([1.0 / L, 0.0]), np.array([0.0, -1.0 / C]))


@pytest.mark.parametrize("kw,model_kw", [(dict(), dict()), (dict(R_f=0.4, Ts=25e-6, L=3e-3, C=60e-6), dict()),
                                         (dict(R_f=0.1), dict(L=2.4e-3, C=33e-6))], ids=["paper", "damped", "mismatch"])
def test_model_constants_are_the_exact_zoh_of_the_lc_filter(kw, model_kw):
    """Every constant of MPCModel against scipy.linalg.expm of the augmented matrix
    [[A, B, D], [0, 0, 0]] Ts = [[Ad, Bd, Dd], [0, I]] (with the filter values the controller
    believes in when they are overridden), and the reference rotation exp(+-j w Ts)."""
    from scipy.linalg import expm
    p = SystemParams(**kw)
    m = MPCModel.from_params(p, **model_kw)
    L, C = model_kw.get("L", p.L), model_kw.get("C", p.C)
    A, B, D = _lc_matrices(L, C, p.R_f)
    M = np.zeros((4, 4))
    M[:2, :2], M[:2, 2], M[:2, 3] = A, B, D
    E = expm(M * p.Ts)
    want = dict(a11=E[0, 0], a12=E[0, 1], a21=E[1, 0], a22=E[1, 1], b1=E[0, 2], b2=E[1, 2], d1=E[0, 3], d2=E[1, 3])
    for k, v in want.items():
        assert getattr(m, k) == pytest.approx(v, rel=1e-12, abs=1e-300), k
    assert m.c_over_ts == pytest.approx(C / p.Ts, rel=1e-15)
    # vref(k+1) = rot vref(k): the paper's reference Vref (sin wt + j cos wt) turns clockwise
    w = 2 * np.pi * p.f * p.Ts
    for rotation, sense in (("positive", 1), ("paper", -1)):
        mr = MPCModel.from_params(dataclasses.replace(p, rotation=rotation), **model_kw)
        assert mr.rot == pytest.approx(np.exp(1j * sense * w), rel=1e-13, abs=1e-15), rotation


def _lc_ode_step(p, i_f, v_c, vi, io):
    """(if, vc) one Ts later under constant vi and io, integrated numerically (alpha and beta
    decouple: the matrices are real): an independent check of the discretisation."""
    from scipy.integrate import solve_ivp
    A, B, D = _lc_matrices(p.L, p.C, p.R_f)
    out = []
    for part in (np.real, np.imag):
        u = B * part(vi) + D * part(io)
        sol = solve_ivp(lambda _t, x: A @ x + u, (0.0, p.Ts), [part(i_f), part(v_c)], method="DOP853",
                        rtol=1e-12, atol=1e-12)
        out.append(sol.y[:, -1])
    return complex(out[0][0], out[1][0]), complex(out[0][1], out[1][1])


def test_model_one_step_prediction_equals_the_plant():
    """MPCModel.predict against (a) the unloaded plant of physics.plant (io = 0; the plant's own ZOH)
    and (b) a numerical integration of the filter with a constant load current, which exercises
    d1 and d2; for every vector, from a state with current and voltage in both axes."""
    p = SystemParams(R_f=0.2)
    m = MPCModel.from_params(p)
    V = voltage_vectors(p.Vdc)
    i_f, v_c, io = 12.0 - 7.0j, -140.0 + 210.0j, 9.0 + 15.0j
    plant = LinearPlant(p, OpenCircuit(), n_sub=1)
    for vi in V:
        plant.set_filter_state(i_f, v_c)
        want_if, want_vc, _ = (a[-1] for a in plant.advance(vi))
        got_if, got_vc = m.predict(i_f, v_c, vi, 0j)
        assert abs(got_if - want_if) < 1e-9 * abs(want_if) and abs(got_vc - want_vc) < 1e-9 * abs(want_vc)
        want_if, want_vc = _lc_ode_step(p, i_f, v_c, vi, io)
        got_if, got_vc = m.predict(i_f, v_c, vi, io)
        assert abs(got_if - want_if) < 1e-8 and abs(got_vc - want_vc) < 1e-8, (vi, got_if - want_if, got_vc - want_vc)
        assert m.predict_vc(i_f, v_c, vi, io) == got_vc


@pytest.mark.parametrize("rotation", ["positive", "paper"])
@pytest.mark.parametrize("delay_comp", [False, True], ids=["no-delay", "delay-comp"])
def test_horizon_two_costs_follow_the_filter_two_periods_ahead(delay_comp, rotation):
    """Horizon 2 (and the delay compensation's x(k+1)) chain predictions, so the if row of the model
    (a11, a12, b1, d1) enters the costs: every cost against the filter integrated numerically
    through the sequence with the load current held."""
    p = SystemParams(rotation=rotation)
    m = MPCModel.from_params(p)
    V = voltage_vectors(p.Vdc)
    i_f, v_c, io, vref, applied = 8.0 + 3.0j, 120.0 - 160.0j, 6.0 - 11.0j, 150.0 + 140.0j, 2
    J = costs(m, MPCOptions(horizon=2, delay_comp=delay_comp), i_f, v_c, io, vref, applied)
    turn = complex(reference(p, p.Ts) / reference(p, 0.0))      # the plant's reference over one period
    x, tg = (i_f, v_c), vref
    if delay_comp:
        x, tg = _lc_ode_step(p, i_f, v_c, V[applied], io), vref * turn ** 2
    for l1 in range(7):
        x1 = _lc_ode_step(p, *x, V[l1], io)
        for l2 in range(7):
            x2 = _lc_ode_step(p, *x1, V[l2], io)
            want = abs(tg - x1[1]) ** 2 + abs(tg * turn - x2[1]) ** 2
            assert J[l1, l2] == pytest.approx(want, rel=1e-8, abs=1e-4), (l1, l2)


def test_stateful_controller_equals_batch_relabelling():
    c = get_condition("S12")
    for opts in (MPCOptions(), MPCOptions(horizon=2), MPCOptions(measured_io=True), MPCOptions(delay_comp=True),
                 MPCOptions(horizon=3), MPCOptions(lambda_u=20.0), MPCOptions(horizon=3, delay_comp=True, lambda_u=5.0)):
        res = run(c.params, c.load, FSMPC(c.params, opts), 0.02, computation_delay=opts.delay_comp)
        lab = label_features(res.inputs.T, c.params, opts)
        assert np.array_equal(lab, res.decisions), opts


def test_horizon_two_is_exhaustive_search():
    p = SystemParams()
    m = MPCModel.from_params(p)
    rng = np.random.default_rng(0)
    V = voltage_vectors(p.Vdc)
    for _ in range(50):
        i_f, v_c, io = (complex(*rng.normal(0, s, 2)) for s in (10, 150, 5))
        vref = 200 * np.exp(1j * rng.uniform(0, 2 * np.pi))
        best, arg = np.inf, None
        for l1, l2 in itertools.product(range(7), range(7)):
            if1, vc1 = m.predict(i_f, v_c, V[l1], io)
            _, vc2 = m.predict(if1, vc1, V[l2], io)
            J = abs(vref - vc1) ** 2 + abs(vref * m.rot - vc2) ** 2
            if J < best:
                best, arg = J, l1
        assert decide(m, MPCOptions(horizon=2), i_f, v_c, io, vref) == arg


def test_relabelling_the_states_another_controller_visits():
    """DAgger's relabelling: the expert's decision at every state of a run driven by another
    controller, given the vectors that controller applied, equals stepping the expert on the
    same measurements with its state synced to the applied vector; vectorised at once."""
    c = get_condition("S20")
    driver = FSMPC(c.params, MPCOptions(delay_comp=True))                 # stands in for a network
    res = run(c.params, c.load, driver, 0.01, computation_delay=True)
    for opts in (MPCOptions(delay_comp=True, horizon=3), MPCOptions(delay_comp=True, horizon=2, lambda_u=10.0)):
        lab = label_features(res.inputs.T, c.params, opts, applied=res.applied)
        expert = FSMPC(c.params, opts)
        step = []
        for x, a in zip(res.inputs, res.applied):
            expert.applied = int(a)
            step.append(expert.step(x))
        assert np.array_equal(lab, step) and not np.array_equal(lab, res.decisions)
    own = run(c.params, c.load, FSMPC(c.params, opts), 0.01, computation_delay=True)
    assert np.array_equal(label_features(own.inputs.T, c.params, opts, applied=own.applied), own.decisions)
    with pytest.raises(ValueError, match="vector indices"):
        label_features(res.inputs.T, c.params, opts, applied=res.applied[:-1])


def _brute_force(m, V, opts, i_f, v_c, io, vref, applied):
    """Every sequence, one at a time, straight from the definition (module docstring of mpc)."""
    x, target = (i_f, v_c), vref
    if opts.delay_comp:
        x, target = m.predict(i_f, v_c, V[applied], io), vref * m.rot ** 2
    J = np.empty((7,) * opts.horizon)
    for seq in itertools.product(range(7), repeat=opts.horizon):
        (xi, xv), t, prev, total = x, target, applied, 0.0
        for n, u in enumerate(seq):
            t = t * m.rot if n else t
            xi, xv = m.predict(xi, xv, V[u], io)
            total += abs(t - xv) ** 2 + opts.lambda_u * SWITCH_COUNTS[prev][u]
            prev = u
        J[seq] = total
    return J


@pytest.mark.parametrize("horizon", [2, 3])
@pytest.mark.parametrize("delay_comp", [False, True], ids=["no-delay", "delay-comp"])
@pytest.mark.parametrize("lambda_u", [0.0, 40.0], ids=["no-switching", "switching"])
def test_costs_equal_brute_force_over_every_sequence(horizon, delay_comp, lambda_u):
    p = SystemParams()
    m = MPCModel.from_params(p)
    V = voltage_vectors(p.Vdc)
    opts = MPCOptions(horizon=horizon, delay_comp=delay_comp, lambda_u=lambda_u)
    rng = np.random.default_rng(horizon + 2 * delay_comp)
    firsts = set()
    for _ in range(12):
        i_f, v_c, io = (complex(*rng.normal(0, s, 2)) for s in (10, 150, 5))
        vref, applied = 200 * np.exp(1j * rng.uniform(0, 2 * np.pi)), int(rng.integers(7))
        J = costs(m, opts, i_f, v_c, io, vref, applied)
        Jb = _brute_force(m, V, opts, i_f, v_c, io, vref, applied)
        assert J.shape == (7,) * horizon
        assert np.allclose(J, Jb, rtol=1e-12, atol=1e-9)
        first = int(np.argmin(Jb.ravel())) // 7 ** (horizon - 1)     # first minimum in l1*49 + l2*7 + l3
        assert decide(m, opts, i_f, v_c, io, vref, applied) == first
        firsts.add(first)
    assert len(firsts) > 1


# A vector table that repeats entries: index j holds inverter vector DUP[j], so every sequence ties
# exactly (the same operations on the same values) with every sequence of the same vectors; the
# first index holding each vector is FIRST_OF[that vector].
DUP = (3, 1, 5, 1, 5, 3, 1)
DISTINCT = (3, 1, 5)
FIRST_OF = {v: DUP.index(v) for v in DISTINCT}          # 3 -> 0, 1 -> 1, 5 -> 2


def _repeated_vector_case(horizon, delay_comp, seed):
    """(duplicated-vector model, options, random states, the expected decision of each): the best
    sequence of distinct vectors by brute force (from the definition), then the first index
    holding its first vector, which is the first sequence of the tie in l1*49 + l2*7 + l3."""
    p = SystemParams()
    m = MPCModel.from_params(p)
    V = voltage_vectors(p.Vdc)
    md = dataclasses.replace(m, vectors=tuple(complex(V[j]) for j in DUP))
    opts = MPCOptions(horizon=horizon, delay_comp=delay_comp)
    rng = np.random.default_rng(seed)
    states, expected = [], []
    while len(states) < 16:
        i_f, v_c, io = (complex(*rng.normal(0, s, 2)) for s in (10, 150, 5))
        vref, applied = 200 * np.exp(1j * rng.uniform(0, 2 * np.pi)), int(rng.integers(7))
        x, target = (i_f, v_c), vref
        if delay_comp:
            x, target = m.predict(i_f, v_c, V[DUP[applied]], io), vref * m.rot ** 2
        J = {}
        for seq in itertools.product(DISTINCT, repeat=horizon):
            (xi, xv), t, total = x, target, 0.0
            for n, v in enumerate(seq):
                t = t * m.rot if n else t
                xi, xv = m.predict(xi, xv, V[v], io)
                total += abs(t - xv) ** 2
            J[seq] = total
        best, second = sorted(J.values())[:2]
        if second - best < 1e-6 * best:                  # keep clear winners: rounding cannot matter
            continue
        win = min(J, key=J.get)
        states.append((i_f, v_c, io, vref, applied))
        expected.append(FIRST_OF[win[0]])
    assert len(set(expected)) == 3                        # every repeated vector wins somewhere
    return md, opts, states, expected


@pytest.mark.parametrize("horizon", [1, 2, 3])
@pytest.mark.parametrize("delay_comp", [False, True], ids=["no-delay", "delay-comp"])
def test_first_minimum_wins_in_sequence_order(horizon, delay_comp):
    """Exact ties between sequences: with a repeated vector table every minimum is shared by
    sequences whose first vectors differ (2 or 3 indices hold each vector), and decide() returns
    the first index, one state at a time and batched; costs() holds the tie exactly."""
    md, opts, states, expected = _repeated_vector_case(horizon, delay_comp, seed=10 * horizon + delay_comp)
    for (i_f, v_c, io, vref, applied), want in zip(states, expected):
        J = costs(md, opts, i_f, v_c, io, vref, applied).ravel()
        firsts = np.flatnonzero(J == J.min()) // 7 ** (horizon - 1)
        assert len(set(firsts.tolist())) >= 2 and firsts[0] == want          # a real tie, first = want
        assert decide(md, opts, i_f, v_c, io, vref, applied) == want
    cols = [np.array(c) for c in zip(*states)]
    assert decide(md, opts, *cols[:4], cols[4]).tolist() == expected


@pytest.mark.parametrize("horizon", [1, 2, 3])
@pytest.mark.parametrize("delay_comp", [False, True], ids=["no-delay", "delay-comp"])
def test_first_minimum_wins_on_ties(horizon, delay_comp):
    """The stateful controller (its own argmin; the scalar form at horizon 1 without the delay) on
    the same exact ties: FSMPC.step returns the first index of the winning vector."""
    md, opts, states, expected = _repeated_vector_case(horizon, delay_comp, seed=7 + 10 * horizon + delay_comp)
    opts = dataclasses.replace(opts, measured_io=True)      # io given, not estimated
    c = FSMPC(SystemParams(), opts)
    c.model = md
    c._b2V = tuple(md.b2 * v for v in md.vectors)            # the scalar form's vector terms
    for (i_f, v_c, io, vref, applied), want in zip(states, expected):
        c.reset()
        c.applied = applied
        x = np.array([i_f.real, i_f.imag, v_c.real, v_c.imag, io.real, io.imag, vref.real, vref.imag])
        assert c.step(x) == want
    # at rest with a zero reference only the zero vector (index 6, 111) predicts vc = 0
    m = MPCModel.from_params(SystemParams())
    assert decide(m, MPCOptions(horizon=horizon), 0j, 0j, 0j, 0j) == 6


def test_switching_term_counts_legs_from_the_vector_applied():
    """lambda_u adds lambda_u x (legs that switch) per transition, the first from FSMPC.applied:
    with delay compensation the vector applied during [k, k+1), without it the one applied
    during [k-1, k) (both the previous decision)."""
    assert SWITCH_COUNTS[0][3] == 3 and SWITCH_COUNTS[6][0] == 2 and SWITCH_COUNTS[1][6] == 1
    assert all(SWITCH_COUNTS[a][b] == sum(x != y for x, y in zip(SWITCH_STATES[a], SWITCH_STATES[b]))
               for a in range(7) for b in range(7))
    p = SystemParams()
    m = MPCModel.from_params(p)
    n = np.asarray(SWITCH_COUNTS, float)
    args = (3 + 1j, 150 - 20j, 1 + 0j, 180 + 60j)
    for dc in (False, True):
        for applied in (0, 4, 6):
            J0 = costs(m, MPCOptions(horizon=3, delay_comp=dc), *args, applied=applied)
            J1 = costs(m, MPCOptions(horizon=3, delay_comp=dc, lambda_u=7.0), *args, applied=applied)
            expect = 7.0 * (n[applied][:, None, None] + n[:, :, None] + n[None, :, :])
            assert np.allclose(J1 - J0, expect, atol=1e-9)
    # the stateful controller counts from its previous decision (the zero vector 111 at k = 0)
    c = FSMPC(p, MPCOptions(lambda_u=30.0))
    x = np.array([3, 1, 150, -20, 1, 0, 180, 60.0])
    u0 = c.step(x)
    assert c.applied == u0
    c.step(x)
    io = io_estimate(c.model, 3 + 1j, 150 - 20j, 150 - 20j)           # the same sample twice: io = if(k-1)
    ref = costs(c.model, MPCOptions(), 3 + 1j, 150 - 20j, io, 180 + 60j)
    assert np.allclose(c.last_costs - ref, 30.0 * n[u0])


def test_switching_effort_lowers_switching_frequency_in_closed_loop():
    """Horizon 3 with the delay: the switching frequency falls with lambda_u while the output
    still tracks (at horizon 1 the same weights cost far more THD: the myopic search cannot see
    the error a saved switching costs later)."""
    c = get_condition("S1")
    f_sw, err_mean = [], []
    for lam in (0.0, 10.0, 100.0):
        res = run(c.params, c.load, FSMPC(c.params, MPCOptions(delay_comp=True, horizon=3, lambda_u=lam)), 0.04,
                  computation_delay=True)
        f_sw.append(switching_frequency_hz(res.applied[res.t > 0.02], 0.02))
        late = res.t > 0.02
        err = np.abs(res.inputs[late, 2] + 1j * res.inputs[late, 3] - (res.inputs[late, 6] + 1j * res.inputs[late, 7]))
        err_mean.append(err.mean())                           # mean |vref - vc| [V]
    assert f_sw[0] > f_sw[1] > f_sw[2] and f_sw[2] < 0.7 * f_sw[0], f_sw
    assert err_mean[2] < 0.05 * c.params.Vref                     # still tracks the reference


def test_delay_semantics_decision_of_k_applied_at_k_plus_1():
    """With --computation-delay the decision computed from the samples of k is applied during
    [k+1, k+2); the delay-compensated expert's state holds the vector applied during [k, k+1)."""
    c = get_condition("S20")
    seen = []

    class Spy(FSMPC):
        def step(self, x):
            seen.append(self.applied)
            return super().step(x)

    for h in (1, 3):
        seen.clear()
        res = run(c.params, c.load, Spy(c.params, MPCOptions(delay_comp=True, horizon=h)), 0.01,
                  computation_delay=True)
        assert res.applied[0] == 6 and np.array_equal(res.applied[1:], res.decisions[:-1])
        assert np.array_equal(seen, res.applied)             # FSMPC.applied = the vector of [k, k+1)


@pytest.mark.parametrize("kw,needle", [(dict(horizon=4), "horizon must be 1, 2 or 3"), (dict(horizon=0), "horizon"),
                                       (dict(horizon=2.5), "horizon"), (dict(horizon=True), "horizon"),
                                       (dict(lambda_u=-1.0), "lambda_u"), (dict(lambda_u=float("nan")), "lambda_u"),
                                       (dict(lambda_u=float("inf")), "lambda_u"), (dict(lambda_u="5"), "lambda_u"),
                                       (dict(lambda_u=2e6), "lambda_u")])
def test_options_are_validated(kw, needle):
    with pytest.raises(ConfigError, match=needle) as e:
        MPCOptions(**kw)
    assert "\n" not in str(e.value)


def test_options_normalise_and_serialise():
    o = MPCOptions(horizon=np.int64(3), lambda_u=5)
    assert o.horizon == 3 and type(o.horizon) is int and o.lambda_u == 5.0 and type(o.lambda_u) is float
    assert MPCOptions(**o.to_dict()) == o and o.uses_applied and not MPCOptions(horizon=3).uses_applied
    assert MPCOptions().to_dict() == {"delay_comp": False, "horizon": 1, "measured_io": False, "lambda_u": 0.0}


def test_delay_compensation_predicts_with_the_applied_vector():
    p = SystemParams()
    m = MPCModel.from_params(p)
    V = voltage_vectors(p.Vdc)
    i_f, v_c, io, vref, applied = 3 + 1j, 150 - 20j, 1 + 0j, 180 + 60j, 2
    J = costs(m, MPCOptions(delay_comp=True), i_f, v_c, io, vref, applied)
    if1, vc1 = m.predict(i_f, v_c, V[applied], io)
    expect = [abs(vref * m.rot ** 2 - m.predict(if1, vc1, V[l], io)[1]) ** 2 for l in range(7)]
    assert np.allclose(J, expect)


def test_mpc_tracks_reference_on_resistive_load():
    c = get_condition("S2")
    res = run(c.params, c.load, FSMPC(c.params), 0.06)
    late = res.t > 0.04
    err = np.abs(res.inputs[late, 2] + 1j * res.inputs[late, 3] - (res.inputs[late, 6] + 1j * res.inputs[late, 7]))
    assert err.mean() < 0.05 * c.params.Vref


@pytest.mark.parametrize("opts", [MPCOptions(), MPCOptions(lambda_u=37.5), MPCOptions(measured_io=True),
                                  MPCOptions(measured_io=True, lambda_u=1e6)])
def test_scalar_step_is_the_array_form_bit_for_bit(opts):
    """FSMPC.step's scalar form (horizon 1, no delay compensation) gives costs() exactly, bits
    and the first-minimum choice, on random states over many magnitudes (some with zero
    components); non-finite states take the array form."""
    p = SystemParams(Ts=33e-6, L=1.7e-3, C=62e-6)
    rng = np.random.default_rng(11)
    c = FSMPC(p, opts)
    assert c._scalar
    for k in range(3000):
        x = rng.standard_normal(8) * 10.0 ** rng.uniform(-3, 3.5)
        if k % 10 == 0:
            x[rng.integers(0, 8, size=4)] = 0.0
        if k % 7 == 0:
            c.reset()
        applied, if_prev, vc_prev = c.applied, c.if_prev, c.vc_prev
        u = c.step(x)
        v_c = complex(x[2], x[3])
        io = complex(x[4], x[5]) if opts.measured_io else io_estimate(c.model, if_prev, vc_prev, v_c)
        J = costs(c.model, opts, complex(x[0], x[1]), v_c, io, complex(x[6], x[7]), applied)
        assert np.asarray(c.last_costs).tobytes() == np.asarray(J).tobytes(), (k, x)
        assert u == int(np.argmin(J))
    with np.errstate(over="ignore", invalid="ignore"):      # overflowing costs (inf)
        for k in range(200):
            x = rng.standard_normal(8) * 10.0 ** rng.uniform(150, 308)
            c.reset()
            u = c.step(x)
            io = complex(x[4], x[5]) if opts.measured_io else io_estimate(c.model, 0j, 0j, complex(x[2], x[3]))
            J = costs(c.model, opts, complex(x[0], x[1]), complex(x[2], x[3]), io, complex(x[6], x[7]), 6)
            assert np.array_equal(np.asarray(c.last_costs), J, equal_nan=True), (k, x)
            assert u == int(np.argmin(J))
    for bad in (np.nan, np.inf):                  # the array form's semantics, not the scalar one's
        c.reset()
        x = np.full(8, 1.0)
        x[2] = bad
        with np.errstate(invalid="ignore", over="ignore"):
            u = c.step(x)
        assert isinstance(c.last_costs, np.ndarray) and u == int(np.argmin(c.last_costs))
    assert not FSMPC(p, MPCOptions(delay_comp=True))._scalar and not FSMPC(p, MPCOptions(horizon=2))._scalar


def test_scalar_step_ties_pick_the_first_minimum():
    c = FSMPC(SystemParams())
    b = c._b2V
    c._b2V = (b[3], b[1], b[5], b[1], b[5], b[3], b[1])        # predictions repeat: costs tie exactly
    target = c.model.a21 * 2.0 + c.model.a22 * 3.0 + b[1]        # vref on vector 1's prediction (io = 0)
    J_u = c._scalar_step(2.0 + 0j, 3.0 + 0j, 0j, target)
    J = c.last_costs
    assert J[1] == J[3] == J[6] == min(J) and J_u == 1
