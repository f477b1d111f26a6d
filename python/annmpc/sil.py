"""Software-in-the-loop (SIL): the generated C controllers (loaded through cffi, see cbuild) run
inside the Python plant simulation, in lockstep with the Python reference they must reproduce.

One simulation loop (:func:`simulate.run`): at every Ts the plant's measurements (after the
optional ADC model) go to a small wrapper controller that steps the C controller and every Python
reference on the *same* values, records what each decided, and returns the decision of the side
chosen by ``apply`` ("c": the C drives the plant, the default; "python": the reference does).

Pairs (C controller -> its reference; the float counterpart; the model's exact function):

=================  =======================================  ========================  ==============
C controller        reference (must match)                  float counterpart         exact
=================  =======================================  ========================  ==============
``mpc_f32``         ``mpc.FSMPC`` (float64)                  --                        --
``mpc_q32``         ``mpc_gen.FixedMPCEmulator`` (bit-exact) ``FSMPC``                 --
``ann_f32``         ``ann_gen.float_emulate`` (float64,      --                        ``ANNController``
                    same table tanh as the C)                                          (true tanh)
``ann_q32/q16``     ``ann_gen.fixed_emulate`` (bit-exact)    ``float_emulate``         ``ANNController``
=================  =======================================  ========================  ==============

Fixed-point controllers get ``CController.quantise(x)`` (round(x * scale), saturated), and so
does their emulation; the comparison covers the decision and the whole integer debug array
(logits or costs) at every step, which must be 100 % identical.

Near ties (float32 controllers). A disagreement at sample k is *explained* when its margin, taken
with the reference's float64 values, is within the float32 rounding bound of the two quantities
compared:

* FS-MPC: margin = J[c] - J[py] >= 0 (reference costs; horizon 2: of the two best sequences);
* ANN:    margin = z[py] - z[c] >= 0 (reference logits);
* bound = beta(c) + beta(py), where beta(l) bounds |float32 C value - exact value| for candidate l,
  from a forward running-error analysis of the template's own operation sequence (every
  operation, the float32 rounding of every input and constant contributes u = 2^-24 of its
  magnitude; first-order terms and their products are kept, see :class:`_E` and
  :func:`ann_logit_bounds`).
Because the C picks c only if its own J(c) <= J(py), a valid bound *must* cover the margin; a
disagreement outside it is a defect (wrong constants, diverged state), never rounding. Why not
"a few ULP of J": the cost is a difference of ~250 V quantities squared, so its rounding is
about 2 |e| delta (e the tracking error ~1 V, delta a few ULP of 250 V), e.g. ~7e-4 V^2 for a
cost of 1.7 V^2 on S1 -- hundreds of ULP of J, yet pure rounding. Measured against the C's
own cost array: never exceeded, and tight (the real error reaches ~1/2 of the FS-MPC bound,
median ~1/12; ~1/10 of the ANN logit bound).

Realism options (all off by default, see :class:`Realism`): ADC quantisation of the measured
phase quantities, one-sample computation delay, and controller model mismatch (the MPC believes
L/C values different from the plant's; the C is regenerated with them).

The MPC C bakes in the plant constants: for a case whose plant differs from the firmware's, the
MPC controllers are regenerated for that plant with the firmware's options (same generator, same
templates) and built separately; rows say whether the C came from the firmware or was regenerated
(``c_source``). The ANN C does not depend on the plant and is always the firmware's.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from . import __version__
from .ann import ANNController, ANNModel, load_model, with_previous
from .cbuild import BuiltControllers, CController, build
from .config import RL, ConfigError, SystemParams, describe_load, load_to_dict
from .conditions import Condition, get_condition, parse_case_list
from .mpc import FSMPC, MPCOptions
from .simulate import SimResult, n_samples, run, switching_frequency_hz
from .simulate import thd_windows as _thd_windows

U32 = 2.0 ** -24                  # unit roundoff of float32 (round to nearest)
APPLY = ("c", "python")
DEFAULT_CASES = ("S1", "S20", "RL", "S33")
SQ3 = math.sqrt(3.0)


# ====================================================================== realism
@dataclass(frozen=True)
class ADC:
    """Uniform mid-tread quantiser of the measured *phase* quantities (what a DSP's ADC sees).

    The alpha-beta measurements are turned into phases a, b, c (inverse Clarke), each phase is
    rounded to the nearest of 2^bits levels over [-fs, +fs) and clipped, and the result is
    transformed back. Channels: filter current and load current with full scale ``i_fs``,
    capacitor voltage with ``v_fs``; the reference is computed in the DSP and not quantised.
    """
    bits: int
    v_fs: float
    i_fs: float

    def __post_init__(self) -> None:
        if not (isinstance(self.bits, int) and 4 <= self.bits <= 24):
            raise ConfigError(f"ADC bits must be an integer in 4..24, got {self.bits!r}")
        for name, v in (("voltage full scale", self.v_fs), ("current full scale", self.i_fs)):
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"ADC {name} must be > 0, got {v!r}")

    @classmethod
    def for_params(cls, params: SystemParams, bits: int = 12, v_fs: float | None = None,
                   i_fs: float | None = None) -> "ADC":
        """Defaults: voltages +-Vdc, currents +-I_range = 4 Vdc sqrt(C/L) (the fixed-point MPC's
        declared current range, mpc_gen.default_ranges)."""
        from .codegen.mpc_gen import default_ranges
        vr, ir = default_ranges(params)
        return cls(int(bits), float(v_fs if v_fs is not None else vr), float(i_fs if i_fs is not None else ir))

    def _q(self, v, fs):
        lsb = 2.0 * fs / 2 ** self.bits
        n = min(max(round(v / lsb), -2 ** (self.bits - 1)), 2 ** (self.bits - 1) - 1)
        return n * lsb

    def _pair(self, a_, b_, fs):
        pa = a_
        pb = -0.5 * a_ + 0.5 * SQ3 * b_
        pc = -0.5 * a_ - 0.5 * SQ3 * b_
        qa, qb, qc = self._q(pa, fs), self._q(pb, fs), self._q(pc, fs)
        return (2.0 / 3.0) * (qa - 0.5 * qb - 0.5 * qc), (qb - qc) / SQ3

    def __call__(self, x):
        y = np.array(x, dtype=float)
        y[0], y[1] = self._pair(y[0], y[1], self.i_fs)
        y[2], y[3] = self._pair(y[2], y[3], self.v_fs)
        y[4], y[5] = self._pair(y[4], y[5], self.i_fs)
        return y

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class Realism:
    """The realism options of a SIL run (all off by default)."""
    adc_bits: int | None = None
    adc_v_fs: float | None = None       # default +-Vdc
    adc_i_fs: float | None = None       # default +-4 Vdc sqrt(C/L)
    delay: bool = False                 # decisions applied one sample late (simulate computation_delay)
    model_L: float | None = None        # the MPC controllers believe this L [H] ...
    model_C: float | None = None        # ... and this C [F]

    def __post_init__(self) -> None:
        for name, v, hi in (("--model-L", self.model_L, 1.0), ("--model-C", self.model_C, 0.1)):
            if v is not None and not (math.isfinite(v) and 0 < v <= hi):
                raise ConfigError(f"{name} must be in (0, {hi:g}], got {v!r}")
        if self.adc_bits is None and (self.adc_v_fs is not None or self.adc_i_fs is not None):
            raise ConfigError("ADC full-scale options need --adc-bits")
        if self.adc_bits is not None:
            ADC(self.adc_bits, 1.0 if self.adc_v_fs is None else self.adc_v_fs,
                1.0 if self.adc_i_fs is None else self.adc_i_fs)        # validates

    def adc(self, params: SystemParams) -> ADC | None:
        if self.adc_bits is None:
            return None
        return ADC.for_params(params, self.adc_bits, self.adc_v_fs, self.adc_i_fs)

    @property
    def mismatch(self) -> dict | None:
        if self.model_L is None and self.model_C is None:
            return None
        return {"L": self.model_L, "C": self.model_C}

    def to_dict(self) -> dict:
        return asdict(self)


def _measure(adc):
    if adc is None or callable(adc):
        return adc
    raise ConfigError(f"adc must be None, an ADC or a callable, got {adc!r}")


# ====================================================================== Python references
class FloatANNReference(ANNController):
    """Python float64 twin of the generated float ANN (its table tanh included):
    ``ann_gen.float_emulate`` behind the controller protocol."""

    takes_int = False

    def __init__(self, model: ANNModel, tanh: str = "table"):
        self.tanh = tanh
        super().__init__(model)
        self.name = f"float_emulate({tanh})"

    def _logits(self, inp):
        from .codegen.ann_gen import float_emulate
        return float_emulate(self.model, inp[None, :], self.tanh)[0]

    def batch(self, X) -> np.ndarray:
        from .codegen.ann_gen import float_emulate
        X = np.asarray(X, dtype=float)
        return float_emulate(self.model, with_previous(X) if self.model.delay else X, self.tanh)


class FixedANNReference:
    """Bit-exact twin of a generated fixed-point ANN (``ann_gen.fixed_emulate``); integer inputs."""

    kind = "ann"
    takes_int = True

    def __init__(self, ctx: dict):
        self.ctx, self.name = ctx, "fixed_emulate"
        self.reset()

    def reset(self) -> None:
        self.prev = np.zeros(8, dtype=np.int64)
        self.last_logits = None

    def step(self, xi) -> int:
        from .codegen.ann_gen import fixed_emulate
        xi = np.asarray(xi, dtype=np.int64)[:8]
        inp = np.concatenate((xi, self.prev)) if self.ctx["delay"] else xi
        self.prev = xi.copy()
        self.last_logits = fixed_emulate(self.ctx, inp[None, :])[0]
        return int(np.argmax(self.last_logits))

    def batch(self, Xi) -> np.ndarray:
        from .codegen.ann_gen import fixed_emulate
        Xi = np.asarray(Xi, dtype=np.int64)
        return fixed_emulate(self.ctx, with_previous(Xi) if self.ctx["delay"] else Xi)


class FixedMPCReference:
    """Bit-exact twin of the generated fixed-point FS-MPC (``mpc_gen.FixedMPCEmulator``)."""

    kind = "fsmpc"
    takes_int = True

    def __init__(self, ctx: dict):
        from .codegen.mpc_gen import FixedMPCEmulator
        self.ctx, self.name = ctx, "FixedMPCEmulator"
        self.em = FixedMPCEmulator(ctx)
        self.last_costs = None

    def reset(self) -> None:
        self.em.reset()
        self.last_costs = None

    def step(self, xi) -> int:
        u = self.em.step(xi)
        self.last_costs = self.em.costs
        return u

    def sync(self, u: int) -> None:
        """The vector actually applied (delay compensation remembers it)."""
        self.em.applied = int(u)


# ====================================================================== float32 rounding bounds
class _E:
    """A float64 value standing for the exact result of an expression, with a bound ``e`` on the
    error of evaluating the same expression in float32 (forward running-error analysis).

    Leaves (inputs, constants) carry u|x| for their rounding to float32; every +, -, * adds
    u (|result| + propagated error). Python evaluates ``a*b + c*d + ...`` left to right, exactly
    as the C does, so the operation sequence is the template's."""

    __slots__ = ("v", "e")

    def __init__(self, v, e=None):
        self.v = float(v)
        self.e = U32 * abs(self.v) if e is None else e

    def __add__(a, b):
        v, e = a.v + b.v, a.e + b.e
        return _E(v, e + U32 * (abs(v) + e))

    def __sub__(a, b):
        v, e = a.v - b.v, a.e + b.e
        return _E(v, e + U32 * (abs(v) + e))

    def __mul__(a, b):
        v = a.v * b.v
        e = abs(a.v) * b.e + abs(b.v) * a.e + a.e * b.e
        return _E(v, e + U32 * (abs(v) + e))


def mpc_cost_bounds(model, options: MPCOptions, x, x_prev, applied: int):
    """(J, beta): the costs of every candidate (float64, horizon 2: 49 sequences in the C's
    l1*7+l2 order) and the bound on |float32 C cost - J| for the inputs ``x``, the previous
    sample's inputs ``x_prev`` (zeros at k = 0) and the vector ``applied`` last step, following
    the operation sequence of codegen/mpc_float.c.j2."""
    c = _E
    A11, A12, A21, A22 = c(model.a11), c(model.a12), c(model.a21), c(model.a22)
    B1, B2, D1, D2, K = c(model.b1), c(model.b2), c(model.d1), c(model.d2), c(model.c_over_ts)
    VA = [c(v.real) for v in model.vectors]
    VB = [c(v.imag) for v in model.vectors]
    if_a, if_b, vc_a, vc_b = c(x[0]), c(x[1]), c(x[2]), c(x[3])
    tg_a, tg_b = c(x[6]), c(x[7])
    if options.measured_io:
        io_a, io_b = c(x[4]), c(x[5])
    else:
        io_a = c(x_prev[0]) - K * (vc_a - c(x_prev[2]))
        io_b = c(x_prev[1]) - K * (vc_b - c(x_prev[3]))
    if options.delay_comp:
        va, vb = VA[applied], VB[applied]
        i1a = A11 * if_a + A12 * vc_a + B1 * va + D1 * io_a
        i1b = A11 * if_b + A12 * vc_b + B1 * vb + D1 * io_b
        v1a = A21 * if_a + A22 * vc_a + B2 * va + D2 * io_a
        v1b = A21 * if_b + A22 * vc_b + B2 * vb + D2 * io_b
        r2 = model.rot ** 2
        R2RE, R2IM = c(r2.real), c(r2.imag)
        ta = R2RE * tg_a - R2IM * tg_b
        tb = R2IM * tg_a + R2RE * tg_b
        if_a, if_b, vc_a, vc_b, tg_a, tg_b = i1a, i1b, v1a, v1b, ta, tb
    out = []
    for l in range(7):
        pa = A21 * if_a + A22 * vc_a + B2 * VA[l] + D2 * io_a
        pb = A21 * if_b + A22 * vc_b + B2 * VB[l] + D2 * io_b
        ea, eb = tg_a - pa, tg_b - pb
        j1 = ea * ea + eb * eb
        if options.horizon == 1:
            out.append(j1)
            continue
        qa = A11 * if_a + A12 * vc_a + B1 * VA[l] + D1 * io_a
        qb = A11 * if_b + A12 * vc_b + B1 * VB[l] + D1 * io_b
        RRE, RIM = c(model.rot.real), c(model.rot.imag)
        t2a = RRE * tg_a - RIM * tg_b
        t2b = RIM * tg_a + RRE * tg_b
        for l2 in range(7):
            ra = A21 * qa + A22 * pa + B2 * VA[l2] + D2 * io_a
            rb = A21 * qb + A22 * pb + B2 * VB[l2] + D2 * io_b
            fa, fb = t2a - ra, t2b - rb
            out.append(j1 + (fa * fa + fb * fb))
    return np.array([j.v for j in out]), np.array([j.e for j in out])


def _gamma(n: int) -> float:
    return n * U32 / (1.0 - n * U32)


def ann_logit_bounds(model: ANNModel, X, tanh: str = "table") -> np.ndarray:
    """Bound on |float32 C logit - float64 reference logit| per sample and class, shape (N, 7).

    Layer 1 (bias + n products, inputs and weights rounded to float32): gamma_{n+3} times
    |b1| + |W1||x|. tanh: the table interpolant and tanh are 1-Lipschitz, so the error carries
    over, plus 6u for the table entries' rounding and the interpolation's own operations
    (|h| <= 1; also covers libm tanhf's few ulp). Layer 2: gamma_{H+3}(|b2| + |W2||h|) + |W2| e_h.
    X holds the model's inputs (16 columns for the delayed-input model)."""
    from .codegen.ann_gen import fold_scaling, tanh_interp_float
    W1, b1 = fold_scaling(model)
    X = np.asarray(X, dtype=float)
    z = X @ W1.T + b1
    ez = _gamma(model.inputs + 3) * (np.abs(X) @ np.abs(W1).T + np.abs(b1))
    h = tanh_interp_float(z) if tanh == "table" else np.tanh(z)
    eh = ez + 6.0 * U32
    aW2 = np.abs(model.W2)
    return _gamma(model.hidden + 3) * (np.abs(h) @ aW2.T + np.abs(model.b2)) + eh @ aW2.T


# ====================================================================== lockstep
class _Side:
    """One controller in the lockstep: records its decision and debug array at every step."""

    def __init__(self, obj, role: str, deferred: bool):
        self.obj, self.role = obj, role
        self.is_c = isinstance(obj, CController)
        self.takes_int = obj.fixed if self.is_c else bool(getattr(obj, "takes_int", False))
        self.kind = obj.kind
        self.deferred = deferred and hasattr(obj, "batch")
        self.u: list = []
        self.dbg: list = []
        self.time_s = 0.0

    def reset(self) -> None:
        self.obj.reset()
        self.u, self.dbg, self.time_s = [], [], 0.0

    def step(self, x, xi) -> int:
        o = self.obj
        if self.is_c:
            t0 = time.perf_counter()
            u = o.step_raw(xi if self.takes_int else x)
            self.time_s += time.perf_counter() - t0
            d = o.debug()
        else:
            u = o.step(xi if self.takes_int else x)
            d = o.last_costs if self.kind == "fsmpc" else o.last_logits
            d = np.ravel(d)
        self.u.append(u)
        self.dbg.append(d)
        return u

    def sync(self, u: int) -> None:
        """Make a Python side remember the vector actually applied (delay compensation only)."""
        if isinstance(self.obj, FSMPC):
            self.obj.applied = int(u)
        elif hasattr(self.obj, "sync"):
            self.obj.sync(u)

    def finish(self, X: np.ndarray, XI: np.ndarray | None):
        if self.deferred:
            o = self.obj
            Z = o.batch(XI if self.takes_int else X)
            self.dbg = Z
            self.u = np.argmax(Z, axis=1)        # first maximum wins, as step() does
        dt = np.int64 if (self.takes_int or self.is_c and self.obj.fixed) else float
        return np.asarray(self.u, dtype=np.int64), np.asarray(self.dbg, dtype=dt)


class _LockstepController:
    """The controller simulate.run sees: steps every side on the same measurements."""

    kind = "lockstep"

    def __init__(self, c_side: _Side, sides: list, apply: str, quantise):
        self.c, self.sides, self.apply = c_side, sides, apply
        self.ref = sides[0]
        self.quantise = quantise
        self.X: list = []
        self.XI: list = []
        self.wall0 = None

    def reset(self) -> None:
        self.c.reset()
        for s in self.sides:
            s.reset()
        self.X, self.XI = [], []
        self.wall0 = time.perf_counter()

    def step(self, x) -> int:
        x = np.array(x, dtype=float)
        xi = self.quantise(x) if self.quantise is not None else None
        self.X.append(x)
        if xi is not None:
            self.XI.append(xi)
        u_c = self.c.step(x, xi)
        u_ref = None
        for s in self.sides:
            if not s.deferred:
                u = s.step(x, xi)
                if s is self.ref:
                    u_ref = u
        u = u_c if self.apply == "c" else u_ref
        for s in self.sides:
            s.sync(u)
        return u


@dataclass
class LockstepResult:
    """Everything one lockstep run recorded; ``stats`` holds the analysed numbers."""
    name: str
    kind: str
    arithmetic: str
    apply: str
    sim: SimResult
    u_c: np.ndarray
    dbg_c: np.ndarray
    u_ref: np.ndarray
    dbg_ref: np.ndarray
    u_float: np.ndarray | None
    dbg_float: np.ndarray | None
    u_exact: np.ndarray | None
    c_time_s: float
    wall_s: float
    disagreements: list = field(default_factory=list)
    stats: dict = field(default_factory=dict)
    meta: dict = field(default_factory=dict)

    def to_dict(self, max_disagreements: int = 20) -> dict:
        return {"controller": self.name, "kind": self.kind, "arithmetic": self.arithmetic, "apply": self.apply,
                **self.meta, **self.stats, "disagreement_list": self.disagreements[:max_disagreements]}


def lockstep(params: SystemParams, load, reference_controller, c_controller: CController, t_end: float,
             apply: str = "c", adc=None, delay: bool = False, model_mismatch=None, *,
             float_reference=None, exact_reference=None, n_sub: int | None = None,
             progress=None) -> LockstepResult:
    """Run the plant with ``c_controller`` and ``reference_controller`` in lockstep.

    ``reference_controller``: what the C must reproduce (FSMPC / FloatANNReference for float32 C,
    FixedMPCReference / FixedANNReference for fixed-point C). ``float_reference`` (fixed-point C:
    the float design, e.g. FSMPC or FloatANNReference) and ``exact_reference`` (ANN:
    ANNController) are compared too. ``adc``: None or a callable on the 8-vector (e.g.
    :class:`ADC`); ``delay``: one-sample computation delay; ``model_mismatch`` ({"L":, "C":})
    is recorded only -- the controllers must have been built with it (:func:`make_pair`).
    Python sides that are stateless given the input sequence (the ANN ones) and do not drive the
    plant are evaluated in one batch after the run (same functions, same inputs).

    Python MPC sides are told the vector actually applied (delay compensation predicts from
    it), so with ``apply="c"`` every step compares the same computation. With ``apply="python"``
    the C keeps its own last choice (cbuild does not expose that field); for delay-compensated
    MPC a float disagreement right after another one is counted as ``state_diverged``."""
    if apply not in APPLY:
        raise ConfigError(f"apply must be one of {', '.join(APPLY)}, got {apply!r}")
    if not isinstance(c_controller, CController):
        raise ConfigError("c_controller must be a cbuild.CController")
    ref_int = bool(getattr(reference_controller, "takes_int", False))
    if ref_int != c_controller.fixed:
        raise ConfigError(f"{c_controller.name}: a {'fixed-point' if c_controller.fixed else 'float'} C controller "
                          f"needs a {'bit-exact integer' if c_controller.fixed else 'float'} reference")
    c_side = _Side(c_controller, "c", deferred=False)
    sides = [_Side(reference_controller, "ref", deferred=(apply == "c"))]
    if float_reference is not None:
        sides.append(_Side(float_reference, "float", deferred=True))
    if exact_reference is not None:
        sides.append(_Side(exact_reference, "exact", deferred=True))
    ctl = _LockstepController(c_side, sides, apply, c_controller.quantise if c_controller.fixed else None)
    t0 = time.perf_counter()
    sim = run(params, load, ctl, t_end, computation_delay=delay, n_sub=n_sub, measure=_measure(adc),
              progress=progress)
    wall = time.perf_counter() - t0
    X = np.asarray(ctl.X)
    XI = np.asarray(ctl.XI, dtype=np.int64) if ctl.XI else None
    u_c, dbg_c = c_side.finish(X, XI)
    u_ref, dbg_ref = sides[0].finish(X, XI)
    fl = next((s for s in sides if s.role == "float"), None)
    ex = next((s for s in sides if s.role == "exact"), None)
    u_f, dbg_f = fl.finish(X, XI) if fl else (None, None)
    u_e, _ = ex.finish(X, XI) if ex else (None, None)
    res = LockstepResult(c_controller.name, c_controller.kind, c_controller.entry["arithmetic"], apply, sim,
                         u_c, dbg_c, u_ref, dbg_ref, u_f, dbg_f, u_e, c_side.time_s, wall)
    res.meta = {"reference": getattr(reference_controller, "name", type(reference_controller).__name__),
                "model_mismatch": model_mismatch, "computation_delay": bool(delay),
                "adc": adc.to_dict() if hasattr(adc, "to_dict") else (None if adc is None else "custom")}
    _analyse(res, X, reference_controller, float_reference)
    return res


def _margins_mpc(J: np.ndarray, u_a: np.ndarray, u_b: np.ndarray, horizon: int):
    """J(best sequence starting with u_a) - J(best sequence starting with u_b), per row."""
    if horizon == 2:
        J = J.reshape(len(J), 7, 7).min(axis=2)
    r = np.arange(len(J))
    return J[r, u_a] - J[r, u_b], J[r, u_b]


def _analyse(res: LockstepResult, X: np.ndarray, ref, fref) -> None:
    n = len(res.u_c)
    st = res.stats
    st["steps"] = int(n)
    agree = res.u_c == res.u_ref
    st["agree_ref"] = float(np.mean(agree))
    st["disagreements"] = int(n - agree.sum())
    st["c_steps_per_s"] = n / res.c_time_s if res.c_time_s > 0 else float("nan")
    st["loop_steps_per_s"] = n / res.wall_s if res.wall_s > 0 else float("nan")
    fixed = res.arithmetic == "fixed"
    dis = []
    if fixed:
        same = agree & np.all(res.dbg_c == res.dbg_ref, axis=1)
        st["identical_steps"] = int(same.sum())
        st["bit_exact"] = bool(same.all())
        bad = np.flatnonzero(~same)
        st["first_mismatch"] = int(bad[0]) if len(bad) else None
        for k in bad[:50]:
            dis.append({"k": int(k), "c": int(res.u_c[k]), "ref": int(res.u_ref[k]),
                        "debug_c": res.dbg_c[k].tolist(), "debug_ref": res.dbg_ref[k].tolist()})
        st["near_ties"] = 0
        st["unexplained"] = int(len(bad))
    elif res.kind == "fsmpc":
        opts, model = ref.options, ref.model
        ks = np.flatnonzero(~agree)
        near = diverged = 0
        for k in ks:
            if opts.delay_comp and res.apply == "python" and k > 0 and res.u_c[k - 1] != res.u_ref[k - 1]:
                # the C remembers its own last choice (not reachable through cbuild), the
                # reference the applied one: after a disagreement they predict from different x(k+1)
                diverged += 1
                dis.append({"k": int(k), "c": int(res.u_c[k]), "ref": int(res.u_ref[k]), "state_diverged": True,
                            "near_tie": False})
                continue
            x_prev = X[k - 1] if k > 0 else np.zeros(8)
            applied = int(res.u_c[k - 1]) if k > 0 else 6
            J, beta = mpc_cost_bounds(model, opts, X[k], x_prev, applied)
            Jr = res.dbg_ref[k]
            if opts.horizon == 2:
                ic = int(np.argmin(res.dbg_c[k]))         # the C's best sequence (first minimum)
                ip = int(np.argmin(Jr))
            else:
                ic, ip = int(res.u_c[k]), int(res.u_ref[k])
            margin = float(Jr[ic] - Jr[ip])
            tol = float(beta[ic] + beta[ip])
            ok = abs(margin) <= tol
            near += ok
            dis.append({"k": int(k), "c": int(res.u_c[k]), "ref": int(res.u_ref[k]), "margin": margin,
                        "tolerance": tol, "relative_margin": margin / max(abs(float(Jr[ip])), 1e-300),
                        "near_tie": bool(ok)})
        st["near_ties"] = int(near)
        st["state_diverged"] = int(diverged)
        st["unexplained"] = int(len(ks) - near - diverged)
    else:  # float ANN
        model = ref.model
        Xm = with_previous(X) if model.delay else X
        bound = ann_logit_bounds(model, Xm, ref.tanh)
        err = np.abs(res.dbg_c - res.dbg_ref)
        st["logit_err_max"] = float(err.max()) if n else 0.0
        st["logit_bound_ratio_max"] = float((err / bound).max()) if n else 0.0
        st["logits_within_bound"] = bool(np.all(err <= bound))
        ks = np.flatnonzero(~agree)
        near = 0
        for k in ks:
            c_, p_ = int(res.u_c[k]), int(res.u_ref[k])
            margin = float(res.dbg_ref[k, p_] - res.dbg_ref[k, c_])
            tol = float(bound[k, c_] + bound[k, p_])
            ok = abs(margin) <= tol
            near += ok
            dis.append({"k": int(k), "c": c_, "ref": p_, "margin": margin, "tolerance": tol, "near_tie": bool(ok)})
        st["near_ties"] = int(near)
        st["unexplained"] = int(len(ks) - near)
    res.disagreements = dis
    if res.u_float is not None:
        af = res.u_c == res.u_float
        st["agree_float"] = float(np.mean(af))
        if res.kind == "fsmpc":
            m, _ = _margins_mpc(np.asarray(res.dbg_float, float), res.u_c, res.u_float, fref.options.horizon)
        else:
            r = np.arange(n)
            m = res.dbg_float[r, res.u_float] - res.dbg_float[r, res.u_c]
        st["float_margin_max"] = float(m.max()) if n else 0.0
        st["float_margin_p99"] = float(np.quantile(m[~af], 0.99)) if (~af).any() else 0.0
    if res.u_exact is not None:
        st["agree_exact"] = float(np.mean(res.u_c == res.u_exact))


# ====================================================================== firmware + pairs
def _json_rt(o):
    return json.loads(json.dumps(o))


class Firmware:
    """A generated firmware folder (manifest + built controllers) and what rebuilds its Python
    references: the model it was generated from and the generator options."""

    def __init__(self, directory, model_path=None):
        self.dir = Path(directory)
        self.built: BuiltControllers = build(self.dir)
        m = self.manifest = self.built.manifest
        try:
            self.params = SystemParams(**m["plant"])
            self.mpc_options = MPCOptions(**m["mpc_options"])
        except (KeyError, TypeError) as e:
            raise ConfigError(f"{self.dir}/manifest.json: missing or bad plant/mpc_options ({e})") from None
        self._model_path = None if model_path is None else Path(model_path)
        self._model = None
        self._mpc_cache: dict = {}

    @property
    def names(self) -> list:
        return [c["name"] for c in self.manifest["controllers"]]

    def entry(self, name: str) -> dict:
        return self.built.entry(name)

    # ---- the model
    def model_file(self) -> Path:
        if self._model_path is not None:
            if not self._model_path.is_file():
                raise ConfigError(f"model {self._model_path} not found")
            return self._model_path
        rec = self.manifest.get("model_file")
        if not rec:
            raise ConfigError(f"{self.dir}/manifest.json does not name its model: pass --model model.json")
        p = Path(rec)
        for cand in (p, self.dir / p, self.dir.parent.parent / p):
            if cand.is_file():
                return cand
        raise ConfigError(f"the model {rec} named by {self.dir}/manifest.json is missing: pass --model "
                          f"or regenerate with `make firmware`")

    @property
    def model(self) -> ANNModel:
        if self._model is None:
            path = self.model_file()
            want = self.manifest.get("model", {}).get("sha256")
            if want and hashlib.sha256(path.read_bytes()).hexdigest() != want:
                raise ConfigError(f"{path} is not the model {self.dir} was generated from (sha256 differs): "
                                  f"regenerate with `make firmware` or pass the right --model")
            self._model = load_model(path)
        return self._model

    # ---- contexts
    @property
    def tanh(self) -> str:
        return self.manifest.get("model", {}).get("tanh", "table")

    def _ranges(self) -> tuple:
        """Fixed MPC ranges: the firmware's explicit ones, or None (= the plant's defaults)."""
        from .codegen.mpc_gen import default_ranges
        for e in self.manifest["controllers"]:
            if e["kind"] == "fsmpc" and e["arithmetic"] == "fixed":
                c = e["context"]
                dv, di = default_ranges(self.params)
                return (None if c["v_range"] == dv else c["v_range"], None if c["i_range"] == di else c["i_range"])
        return None, None

    def _decorate(self, ctx: dict) -> dict:
        from .codegen import firmware as fwm
        ctx["version"] = __version__
        ctx["in_type"] = "float" if ctx["arithmetic"] == "float32" else "int32_t"
        ctx["state_fields"] = fwm._state_fields(ctx)
        ctx["title"] = fwm._title(ctx)
        return ctx

    def context(self, name: str, params: SystemParams | None = None, model_L=None, model_C=None) -> dict:
        """The full (integer arrays included) context of controller ``name``; for an MPC, for
        the plant ``params`` (default: the firmware's) and the believed L/C."""
        from .codegen import ann_gen, mpc_gen
        e = self.entry(name)
        if e["kind"] == "ann":
            if e["arithmetic"] == "float32":
                ctx = ann_gen.float_context(self.model, name, self.tanh)
            else:
                c = e["context"]
                ctx = ann_gen.fixed_context(self.model, name, int(c["width"]), float(c["margin"]))
        else:
            p = self.params if params is None else params
            if e["arithmetic"] == "float32":
                ctx = mpc_gen.float_context(p, self.mpc_options, name, model_L=model_L, model_C=model_C)
            else:
                vr, ir = self._ranges()
                ctx = mpc_gen.fixed_context(p, self.mpc_options, name, v_range=vr, i_range=ir,
                                            model_L=model_L, model_C=model_C)
        ctx = self._decorate(ctx)
        if e["kind"] == "ann" or (params is None and model_L is None and model_C is None):
            from .codegen.firmware import _json_safe_ctx
            if _arith(_json_rt(_json_safe_ctx(ctx))) != _arith(_json_rt(e["context"])):
                raise ConfigError(f"{name}: the context rebuilt from the model and options differs from "
                                  f"{self.dir}/manifest.json (generated by another version?): run `make firmware`")
        return ctx

    # ---- MPC C for a given plant
    def mpc_build(self, params: SystemParams, model_L=None, model_C=None):
        """(BuiltControllers, {name: ctx}, source) of the MPC controllers for plant ``params`` and
        believed L/C: the firmware's own build when their contexts equal the manifest's (same
        constants: "firmware"), else the same generator's output for them, written to a cache
        folder and built separately ("regenerated")."""
        key = (tuple(sorted(params.to_dict().items())), model_L, model_C)
        if key in self._mpc_cache:
            return self._mpc_cache[key]
        from .codegen import firmware as fwm
        from .codegen.render import environment, render
        env = environment()
        names = [e["name"] for e in self.manifest["controllers"] if e["kind"] == "fsmpc"]
        ctxs, files, entries = {}, {}, []
        for name in names:
            ctx = self.context(name, params, model_L, model_C)
            ctxs[name] = ctx
            e = dict(self.entry(name))
            files[e["header"]] = render(env, "controller.h.j2", ctx)
            files[e["sources"][0]] = render(env, fwm._template(ctx), ctx)
            e.update(title=ctx["title"], ops=ctx["ops"], context=_json_rt(fwm._json_safe_ctx(ctx)))
            entries.append(e)
        # Same plain-data context as the firmware's = same constants: test the firmware's own C.
        if all(_constants(e["context"]) == _constants(self.entry(e["name"])["context"]) for e in entries):
            out = (self.built, ctxs, "firmware")
        else:
            for h in self.manifest.get("support_headers", fwm.SUPPORT_HEADERS):
                files[h] = (self.dir / h).read_text(encoding="utf-8")
            man = {"schema": fwm.MANIFEST_SCHEMA, "generator": "annmpc", "generator_version": __version__,
                   "support_headers": list(self.manifest.get("support_headers", fwm.SUPPORT_HEADERS)),
                   "plant": params.to_dict(), "mpc_options": self.mpc_options.to_dict(),
                   "model_mismatch": {"L": model_L, "C": model_C}, "regenerated_from": str(self.dir),
                   "controllers": entries,
                   "files": {f: hashlib.sha256(t.encode()).hexdigest() for f, t in sorted(files.items())}}
            d = _sil_gen_dir() / hashlib.sha256(json.dumps(man, sort_keys=True).encode()).hexdigest()[:16]
            if not (d / "manifest.json").is_file():
                from .codegen.render import atomic_dir
                with atomic_dir(d) as tmp:
                    for f, t in sorted(files.items()):
                        (tmp / f).write_text(t, encoding="utf-8")
                    (tmp / "manifest.json").write_text(json.dumps(man, indent=2) + "\n", encoding="utf-8")
            out = (build(d), ctxs, "regenerated")
        self._mpc_cache[key] = out
        return out


def _arith(ctx: dict) -> dict:
    """A context without what does not change the arithmetic (the op counts of the budget)."""
    return {k: v for k, v in ctx.items() if k != "ops"}


def _constants(ctx: dict) -> dict:
    """An MPC context without the plant values its C does not depend on (Vref, f, rotation enter
    only through the rotation constants, which are separate keys), nor the op counts."""
    out = _arith(ctx)
    out["params"] = {k: ctx.get("params", {}).get(k) for k in ("Ts", "L", "C", "Vdc", "R_f")}
    return out


def _sil_gen_dir() -> Path:
    root = os.environ.get("ANNMPC_SIL_DIR")
    return Path(root) if root else Path.home() / ".cache" / "annmpc" / "sil"


@dataclass
class Pair:
    """A C controller with its references (see the module docstring's table)."""
    name: str
    kind: str
    arithmetic: str
    c: CController
    reference: object
    float_reference: object | None
    exact_reference: object | None
    c_source: str


def make_pair(fw: Firmware, name: str, params: SystemParams, model_L=None, model_C=None) -> Pair:
    e = fw.entry(name)
    kind, ar = e["kind"], e["arithmetic"]
    if kind == "fsmpc":
        built, ctxs, source = fw.mpc_build(params, model_L, model_C)
        c = CController(built, name)
        fsmpc = FSMPC(params, fw.mpc_options, model_L=model_L, model_C=model_C)
        if ar == "float32":
            return Pair(name, kind, ar, c, fsmpc, None, None, source)
        return Pair(name, kind, ar, c, FixedMPCReference(ctxs[name]), fsmpc, None, source)
    c = CController(fw.built, name)
    exact = ANNController(fw.model)
    if ar == "float32":
        return Pair(name, kind, ar, c, FloatANNReference(fw.model, fw.tanh), None, exact, "firmware")
    return Pair(name, kind, ar, c, FixedANNReference(fw.context(name)), FloatANNReference(fw.model, fw.tanh),
                exact, "firmware")


def case_params(fw: Firmware, case: Condition, kind: str) -> SystemParams:
    """The case's plant with the reference rotation the controller was built for: the model's
    training rotation for the ANN, the firmware plant's for the MPC (its constants depend on it
    with delay compensation or horizon 2). The rotation only changes the reference's sense."""
    rot = fw.manifest.get("model", {}).get("rotation") if kind == "ann" else fw.params.rotation
    return case.params.with_(rotation=rot) if rot else case.params


def python_reference(fw: Firmware, kind: str, params: SystemParams, model_L=None, model_C=None):
    """The Python float controller a user simulates (the THD baseline)."""
    if kind == "fsmpc":
        return FSMPC(params, fw.mpc_options, model_L=model_L, model_C=model_C)
    return ANNController(fw.model)


# ====================================================================== cases
def rl_case() -> Condition:
    """RL load 100 ohm + 10 mH at the paper's Table II plant (Vdc 500 V, C 40 uF, L 2 mH, Ts 30 us)."""
    return Condition("RL", SystemParams(), RL(100.0, 10e-3), 0.14)


def get_case(name: str) -> Condition:
    if name.strip().upper() == "RL":
        return rl_case()
    return get_condition(name)


def parse_cases(text: str) -> list:
    """'S1,S20,RL' or ranges 'S1-S10' (conditions.parse_case_list, plus the RL case)."""
    out = []
    for item in (s.strip() for s in str(text).split(",")):
        if item.upper() == "RL":
            out.append(rl_case())
        elif item:
            out.extend(get_condition(n) for n in parse_case_list(item))
    if not out:
        raise ConfigError("no cases given")
    return out


def resolve_controllers(fw: Firmware, text: str | None) -> list:
    """Controller names from 'mpc_f32,ann_q16' (prefix optional); None = all in the manifest."""
    if not text:
        return fw.names
    out = []
    for item in (s.strip() for s in text.split(",")):
        if not item:
            continue
        hits = [n for n in fw.names if n == item or n.endswith("_" + item)]
        if len(hits) != 1:
            raise ConfigError(f"unknown controller {item!r} (have: {', '.join(fw.names)})")
        out.append(hits[0])
    return out


# ====================================================================== the SIL run
def _rel(a: float, b: float) -> float:
    return (a - b) / b if b else float("nan")


DEFAULT_THD_WINDOWS = 20


def windows_that_fit(params: SystemParams, t_end: float, thd_start: float, cycles: int = 2) -> int:
    return int(math.floor((t_end - thd_start) * params.f / cycles + 1e-9))


def _f_sw(res: SimResult) -> float:
    """``summary``'s average switching frequency, without the rest of the summary."""
    return switching_frequency_hz(res.applied, res.t[-1] + res.params.Ts)


def _thd_stats(v: list) -> dict:
    a = np.asarray(v, dtype=float)
    sd = float(a.std(ddof=1)) if len(a) > 1 else float("nan")
    return {"mean": float(a.mean()), "sd": sd, "first": float(a[0]), "windows": a.tolist()}


def run_length(case: Condition, t_end: float | None, thd_windows: int | None, thd_start: float = 0.07):
    """(simulated time, THD windows) of one case: by default long enough for
    ``DEFAULT_THD_WINDOWS`` windows; with ``t_end`` the windows that fit (or exactly
    ``thd_windows``, which must fit)."""
    f = case.params.f
    if thd_windows is not None and not (isinstance(thd_windows, int) and 1 <= thd_windows <= 500):
        raise ConfigError(f"--thd-windows must be an integer in 1..500, got {thd_windows!r}")
    if t_end is None:
        W = thd_windows or DEFAULT_THD_WINDOWS
        return max(case.t_end, thd_start + 2.0 * W / f), W
    T = float(t_end)
    fit = windows_that_fit(case.params, T, thd_start)
    if fit < 1:
        raise ConfigError(f"--t-end {T:g} s is shorter than the THD window ({thd_start:g} s + 2 cycles)")
    if thd_windows is not None and thd_windows > fit:
        raise ConfigError(f"--t-end {T:g} s holds {fit} THD window(s) of 2 cycles after {thd_start:g} s, "
                          f"not --thd-windows {thd_windows}")
    return T, thd_windows or fit


def run_sil(fw: Firmware, cases: list, controllers: list, *, t_end: float | None = None, apply: str = "c",
            realism: Realism = Realism(), thd_windows: int | None = None, thd_start: float = 0.07,
            progress=None, keep_sims: bool = False) -> dict:
    """Every controller on every case; see :func:`lockstep`.

    Per row: lockstep agreement numbers, and THD with the C in the loop against the Python float
    reference a user simulates (FSMPC / ANNController) under the same realism options.

    Which THD. FS-MPC's loop (and an ANN imitating it) is chaotic: one changed decision -- a
    near tie resolved the other way, one LSB of a fixed-point cost -- reorders the switching
    from then on, and the THD of one 2-cycle window (the paper's powergui setting) is one draw
    of a random quantity: on S1-S10 consecutive windows of the *same* Python run scatter by
    4-15 % (relative sd). Two trajectories that have parted therefore differ by ~14 % on
    average in a single window however good the C is. The compared THD is the mean of the
    paper's 2-cycle THD over ``thd_windows`` consecutive windows from ``thd_start`` (default
    20 windows, 0.07-0.87 s at 50 Hz): the steady-state THD, whose sampling error shrinks as
    1/sqrt(windows) and is reported with it (``thd_rel_se``, from the window-to-window scatter
    of both runs). The first window alone, the paper's number, is in the row as well.
    ``progress(n)`` is called with the number of plant steps just done. Returns a JSON-able
    report (plus ``sims`` {(controller, case): (C run, Python run)} if asked)."""
    rows, sims = [], {}
    L_, C_ = realism.model_L, realism.model_C

    def tick(k, N):
        if progress is not None and (k % 256 == 255 or k == N - 1):
            progress(256 if k % 256 == 255 else (k % 256) + 1)

    kinds = sorted({fw.entry(n)["kind"] for n in controllers})
    plan = [run_length(case, t_end, thd_windows, thd_start) for case in cases]    # all errors first
    for case, (T, W) in zip(cases, plan):
        P = {kind: case_params(fw, case, kind) for kind in kinds}
        adc = realism.adc(case.params)
        sim_args = dict(computation_delay=realism.delay, progress=tick)
        base = {}
        for kind in kinds:
            params = P[kind]
            r = run(params, case.load, python_reference(fw, kind, params, L_, C_), T, measure=adc, **sim_args)
            base[kind] = (r, _thd_stats(_thd_windows(r, thd_start=thd_start, windows=W)))
        for name in controllers:
            kind = fw.entry(name)["kind"]
            params = P[kind]
            mm = (L_, C_) if kind == "fsmpc" else (None, None)
            pair = make_pair(fw, name, params, *mm)
            lr = lockstep(params, case.load, pair.reference, pair.c, T, apply=apply, adc=adc, delay=realism.delay,
                          model_mismatch=realism.mismatch if kind == "fsmpc" else None,
                          float_reference=pair.float_reference, exact_reference=pair.exact_reference,
                          progress=tick)
            sim_c = lr.sim if apply == "c" else run(params, case.load, pair.c, T, measure=adc, **sim_args)
            tc = _thd_stats(_thd_windows(sim_c, thd_start=thd_start, windows=W))
            r_py, tp = base[kind]
            row = lr.to_dict()
            row.update({"case": case.name, "load": describe_load(case.load), "load_spec": load_to_dict(case.load),
                        "params": params.to_dict(), "t_end_s": T, "c_source": pair.c_source,
                        "python_reference": "FSMPC" if kind == "fsmpc" else "ANNController",
                        "thd_windows": W, "thd_c": tc["mean"], "thd_python": tp["mean"],
                        "thd_rel_diff": _rel(tc["mean"], tp["mean"]),
                        "thd_rel_se": (math.sqrt((tc["sd"] ** 2 + tp["sd"] ** 2) / W) / tp["mean"]
                                       if W > 1 and tp["mean"] else float("nan")),
                        "thd_window_rel_sd_python": tp["sd"] / tp["mean"] if tp["mean"] else float("nan"),
                        "thd_c_first_window": tc["first"], "thd_python_first_window": tp["first"],
                        "thd_c_windows": tc["windows"], "thd_python_windows": tp["windows"],
                        "f_sw_c_Hz": _f_sw(sim_c), "f_sw_python_Hz": _f_sw(r_py)})
            rows.append(row)
            if keep_sims:
                sims[(name, case.name)] = (sim_c, r_py)
    report = {"firmware": str(fw.dir), "plant_of_firmware": fw.params.to_dict(),
              "mpc_options": fw.mpc_options.to_dict(), "apply": apply, "realism": realism.to_dict(),
              "thd_start_s": thd_start, "thd_window_cycles": 2, "rows": rows, "acceptance": acceptance(rows)}
    if keep_sims:
        report["sims"] = sims
    return report


def acceptance(rows: list) -> dict:
    """The issue's acceptance numbers over the rows given. THD: |THD_C - THD_py| <= 10 % of
    THD_py, both the steady-state THD of :func:`run_sil` (mean over the row's windows)."""
    f = [r for r in rows if r["arithmetic"] == "float32"]
    q = [r for r in rows if r["arithmetic"] == "fixed"]
    n_f = sum(r["steps"] for r in f)
    out = {
        "float32_agree": (sum(r["steps"] * r["agree_ref"] for r in f) / n_f) if n_f else None,
        "float32_disagreements": sum(r["disagreements"] for r in f),
        "float32_unexplained": sum(r["unexplained"] for r in f),
        "fixed_bit_exact": all(r.get("bit_exact", False) for r in q) if q else None,
        "fixed_vs_float_min": min((r["agree_float"] for r in q), default=None),
        "thd_fixed_within_10pct": {f"{r['controller']}@{r['case']}": bool(abs(r["thd_rel_diff"]) <= 0.10) for r in q},
        # for information: the same test on the first window alone (one draw of a chaotic loop)
        "thd_fixed_first_window_within_10pct": {
            f"{r['controller']}@{r['case']}": bool(abs(_rel(r["thd_c_first_window"], r["thd_python_first_window"]))
                                                   <= 0.10) for r in q},
    }
    out["float32_ok"] = (out["float32_agree"] is None or out["float32_agree"] >= 0.9999) and out["float32_unexplained"] == 0
    out["hard_failure"] = bool(out["float32_unexplained"] or (q and not out["fixed_bit_exact"]))
    return out


def total_steps(fw: Firmware, cases: list, controllers: list, *, t_end: float | None = None, apply: str = "c",
                thd_windows: int | None = None, thd_start: float = 0.07) -> int:
    """Plant steps :func:`run_sil` will simulate (for a progress bar)."""
    kinds = len({fw.entry(n)["kind"] for n in controllers})
    tot = 0
    for c in cases:
        N = n_samples(c.params, run_length(c, t_end, thd_windows, thd_start)[0])
        tot += N * (kinds + len(controllers) * (1 if apply == "c" else 2))
    return tot
