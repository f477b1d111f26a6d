"""Tie order of the generated FS-MPC C: the first minimum in the sequence order l1*49 + l2*7 + l3
wins (README, --horizon), in the fixed-point controller (and its Python emulation) and in the
float32 one, checked against each controller's own debug cost array.

The fixed-point costs are integers (Q_J), so a closed-loop run meets exact ties among the minima
(for instance the RL case at horizon 1, step 1684: cost[0] == cost[5]); each run below asserts
that such a tie whose first and last minimum have different first vectors occurs, so that a
last-minimum rule cannot pass. The float32 costs meet no exact tie in these runs (measured: none in
any variant); their rule is asserted on every step anyway, and exact ties in both controllers are
built by generating them from a model whose vector table repeats entries."""
import dataclasses
import os
import shutil

import numpy as np
import pytest

from annmpc.codegen.firmware import FirmwareOptions, contexts, generate
from annmpc.codegen.mpc_gen import FixedMPCEmulator
from annmpc.control.mpc import FSMPC, MPCOptions
from annmpc.physics.simulate import run
from annmpc.verify import cases
from annmpc.verify.cbuild import CController, build
from gen_probe import random_model


def _have_cc() -> bool:
    return any(shutil.which(c) for c in (os.environ.get("CC", "cc"), "gcc", "clang"))


pytestmark = pytest.mark.skipif(not _have_cc(), reason="no C compiler (cc, gcc or clang) for the cffi build")

MPC_PREFIXES = ("annmpc_mpc_q32", "annmpc_mpc_f32")
VARIANTS = {
    "h1": MPCOptions(),
    "h1_delay": MPCOptions(delay_comp=True),
    "h2": MPCOptions(horizon=2),
    "h2_delay": MPCOptions(horizon=2, delay_comp=True),
    "h3": MPCOptions(horizon=3),
    "h3_delay": MPCOptions(horizon=3, delay_comp=True),
}
# (case, variant): S1 (Ts 25 us, 10 ohm) meets exact fixed-point ties whose first vectors differ in
# every variant within 0.14 s; RL at horizon 1 is the reviewer's case (step 1684)
CLOSED_LOOP = [("S1", v) for v in VARIANTS] + [("RL", "h1")]

_BUILT: dict = {}


def _firmware(tmp_path_factory, case: str, variant: str):
    """(built extension, the fixed-point context) of the two FS-MPC controllers generated for the
    case's plant and the variant's options (generated and compiled once per module run)."""
    key = (case, variant)
    if key not in _BUILT:
        params = cases.get_case(case).params
        opts = FirmwareOptions(mpc=VARIANTS[variant], controllers=MPC_PREFIXES)
        d = tmp_path_factory.mktemp(f"ties_{case}_{variant}") / "gen"
        model = random_model()                          # not used by the MPC controllers
        generate(model, params, d, opts)
        ctx = {c["prefix"]: c for c in contexts(model, params, opts)}["annmpc_mpc_q32"]
        _BUILT[key] = (build(d), ctx)
    return _BUILT[key]


class _Recorder:
    """A C controller in the loop that keeps, for every step, the inputs it was given (the C ABI's:
    Q16 integers for the fixed point), its decision and its debug cost array."""

    def __init__(self, cc: CController):
        self.cc = cc
        self.reset()

    def reset(self):
        self.cc.reset()
        self.raw, self.u, self.J = [], [], []

    def step(self, x) -> int:
        raw = self.cc.quantise(x) if self.cc.fixed else [float(v) for v in x]
        u = self.cc.step_raw(raw)
        self.raw.append(raw)
        self.u.append(u)
        self.J.append(self.cc.debug())
        return u


def _first_and_last_minimum(J: np.ndarray, horizon: int):
    """First vector of the first and of the last minimal sequence of every row (sequence index
    l1*7^(h-1) + ... + lh, so the first vector is index // 7^(h-1))."""
    is_min = J == J.min(axis=1, keepdims=True)
    first = np.argmax(is_min, axis=1)                       # first True
    last = J.shape[1] - 1 - np.argmax(is_min[:, ::-1], axis=1)
    return first // 7 ** (horizon - 1), last // 7 ** (horizon - 1)


def _closed_loop(tmp_path_factory, case, variant, prefix):
    c = cases.get_case(case)
    opts = VARIANTS[variant]
    built, ctx = _firmware(tmp_path_factory, case, variant)
    rec = _Recorder(CController(built, prefix))
    run(c.params, c.load, rec, 0.14, computation_delay=opts.delay_comp)
    J, u = np.asarray(rec.J), np.asarray(rec.u)
    assert J.shape == (len(u), 7 ** opts.horizon)
    return rec, J, u, ctx


def _emulator_at(ctx, raw, u, k):
    """The emulation put in the C's state before step k (the clamped inputs of step k-1 and its
    decision, what the C keeps), then stepped on the inputs of step k: (decision, costs)."""
    em = FixedMPCEmulator(ctx)
    if k > 0:
        prev = raw[k - 1]
        em.if_prev = [int(np.clip(v, -em.imax, em.imax)) for v in prev[0:2]]
        em.vc_prev = [int(np.clip(v, -em.vmax, em.vmax)) for v in prev[2:4]]
        em.applied = int(u[k - 1])
    return em.step(raw[k]), em.costs


@pytest.mark.parametrize("case,variant", CLOSED_LOOP, ids=[f"{c}-{v}" for c, v in CLOSED_LOOP])
def test_fixed_c_first_minimum_wins_on_closed_loop_cost_ties(tmp_path_factory, case, variant):
    """annmpc_mpc_q32 driving the plant for 0.14 s: on every step the decision is the first vector
    of the first minimum of the C's own cost[]; some steps are exact integer ties whose first and
    last minimum start with different vectors (so a '<=' in the C's argmin, which picks the last,
    fails here); at those steps the Python emulation, put in the C's state, gives the same costs
    and decision."""
    h = VARIANTS[variant].horizon
    rec, J, u, ctx = _closed_loop(tmp_path_factory, case, variant, "annmpc_mpc_q32")
    first, last = _first_and_last_minimum(J, h)
    bad = np.flatnonzero(u != first)
    assert bad.size == 0, [(int(k), int(u[k]), int(first[k]), int(last[k])) for k in bad[:5]]
    ties = np.flatnonzero(first != last)
    assert ties.size >= 1, "no exact cost tie between different first vectors: the test lost its teeth"
    for k in ties:
        assert _emulator_at(ctx, rec.raw, u, int(k)) == (u[k], rec.J[k]), int(k)
    k = min(len(u) - 1, int(ties[0]) + 7)                # and a step that is no tie
    assert _emulator_at(ctx, rec.raw, u, k) == (u[k], rec.J[k])


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_float_c_first_minimum_rule_in_closed_loop(tmp_path_factory, variant):
    """annmpc_mpc_f32 driving the plant: the decision is the first vector of the first minimum of
    its own cost[] on every step. Exact float32 ties between different first vectors do not occur
    in these runs (none measured in any variant), so this alone cannot tell first from last: the
    tie is exercised by test_c_first_minimum_wins_with_duplicated_vectors."""
    h = VARIANTS[variant].horizon
    _rec, J, u, _ctx = _closed_loop(tmp_path_factory, "S1", variant, "annmpc_mpc_f32")
    first, _last = _first_and_last_minimum(J, h)
    assert np.array_equal(u, first), np.flatnonzero(u != first)[:5]
    assert len(set(u.tolist())) == 7                     # every vector is chosen at some step


# the vector table of a controller whose vectors repeat: index j holds inverter vector DUP[j], so
# every sequence ties exactly with every sequence of the same vectors (the first index of each
# repeated vector: 0 for vector 3, 1 for vector 1, 2 for vector 5)
DUP = (3, 1, 5, 1, 5, 3, 1)
FIRST_OF = {j: DUP.index(DUP[j]) for j in range(7)}


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_c_first_minimum_wins_with_duplicated_vectors(tmp_path_factory, monkeypatch, variant):
    """Both FS-MPC controllers generated from a model whose vector table repeats (DUP: the same
    constants, so the same bits, for the repeated entries): on recorded closed-loop inputs every
    step is an exact tie among several sequences with different first vectors, in float32 as in
    fixed point; the decision is always the first index of the winning vector (0, 1 or 2, never
    3 .. 6), the first minimum of the C's own cost[], and the fixed-point emulation agrees."""
    from annmpc.codegen import mpc_gen
    from annmpc.control.mpc import MPCModel

    class DupModel:
        @staticmethod
        def from_params(p, **kw):
            m = MPCModel.from_params(p, **kw)
            return dataclasses.replace(m, vectors=tuple(m.vectors[j] for j in DUP))

    opts = VARIANTS[variant]
    h = opts.horizon
    c = cases.get_case("S1")
    X = run(c.params, c.load, FSMPC(c.params), 0.015).inputs        # the expert's closed loop
    monkeypatch.setattr(mpc_gen, "MPCModel", DupModel)
    fopts = FirmwareOptions(mpc=opts, controllers=MPC_PREFIXES)
    d = tmp_path_factory.mktemp(f"ties_dup_{variant}") / "gen"
    model = random_model()
    generate(model, c.params, d, fopts)
    ctx = {x["prefix"]: x for x in contexts(model, c.params, fopts)}["annmpc_mpc_q32"]
    monkeypatch.undo()
    built = build(d)
    em = FixedMPCEmulator(ctx)
    for prefix in MPC_PREFIXES:
        cc = CController(built, prefix)
        u, J = [], []
        for x in X:
            raw = cc.quantise(x) if cc.fixed else [float(v) for v in x]
            u.append(cc.step_raw(raw))
            J.append(cc.debug())
            if cc.fixed:
                assert (em.step(raw), em.costs) == (u[-1], J[-1])
        u, J = np.asarray(u), np.asarray(J)
        first, last = _first_and_last_minimum(J, h)
        assert np.array_equal(u, first), (prefix, np.flatnonzero(u != first)[:5])
        assert np.all(first != last), prefix                      # every step an exact tie
        assert all(FIRST_OF[int(v)] == v for v in u) and len(set(u.tolist())) == 3, prefix
