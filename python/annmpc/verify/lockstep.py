"""The lockstep harness: one simulation loop (:func:`physics.simulate.run`) in which, at every
Ts, the plant's measurements (after the optional ADC model) go to a wrapper controller that steps
the C controller and every Python reference on the *same* values, records what each decided,
and returns the decision of the side chosen by ``apply`` ("c": the C drives the plant, the
default; "python": the reference does). :func:`lockstep` then analyses the records: agreement,
bit-exactness of fixed point, near ties of float32 (see :mod:`annmpc.verify.roundoff`).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ..control import features as feat
from ..control.ann import decide
from ..errors import ConfigError
from ..physics.params import SystemParams
from ..physics.simulate import SimResult, run
from .cbuild import is_c_controller
from .realism import _measure
from .roundoff import ann_logit_bounds, mpc_cost_bounds

APPLY = ("c", "python")


class _Side:
    """One controller in the lockstep: records its decision and debug array at every step."""

    def __init__(self, obj, role: str, deferred: bool):
        self.obj, self.role = obj, role
        self.is_c = is_c_controller(obj)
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
        """Tell a side the vector actually applied (delay compensation, the switching term and a
        network's applied-vector input start from it)."""
        if hasattr(self.obj, "sync"):
            self.obj.sync(u)

    def finish(self, X: np.ndarray, XI: np.ndarray | None, applied: np.ndarray):
        """``applied``: the vector being applied at each sample (the driving side's previous
        decision), which the deferred ANN sides need as an input."""
        if self.deferred:
            o = self.obj
            Z = o.batch(XI if self.takes_int else X, applied)
            self.dbg = Z
            self.u = decide(Z) if self.kind == "ann" else np.argmax(Z, axis=1)   # as step() does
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
        self.c.sync(u)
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


def lockstep(params: SystemParams, load, reference_controller, c_controller, t_end: float,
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

    Every side, the C included (its state's ``applied`` field), is told the vector actually
    applied after each step (delay compensation predicts from it, and a network may take it as
    an input), so every step compares the same computation whichever side drives the plant."""
    if apply not in APPLY:
        raise ConfigError(f"apply must be one of {', '.join(APPLY)}, got {apply!r}")
    if not is_c_controller(c_controller):
        raise ConfigError("c_controller must follow the C controller protocol (cbuild.CController)")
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
    applied = feat.applied_from_decisions(sim.decisions)
    u_c, dbg_c = c_side.finish(X, XI, applied)
    u_ref, dbg_ref = sides[0].finish(X, XI, applied)
    fl = next((s for s in sides if s.role == "float"), None)
    ex = next((s for s in sides if s.role == "exact"), None)
    u_f, dbg_f = fl.finish(X, XI, applied) if fl else (None, None)
    u_e, _ = ex.finish(X, XI, applied) if ex else (None, None)
    res = LockstepResult(c_controller.name, c_controller.kind, c_controller.entry["arithmetic"], apply, sim,
                         u_c, dbg_c, u_ref, dbg_ref, u_f, dbg_f, u_e, c_side.time_s, wall)
    res.meta = {"reference": getattr(reference_controller, "name", type(reference_controller).__name__),
                "model_mismatch": model_mismatch, "computation_delay": bool(delay),
                "adc": adc.to_dict() if hasattr(adc, "to_dict") else (None if adc is None else "custom")}
    _analyse(res, X, applied, reference_controller, float_reference)
    return res


def _margins_mpc(J: np.ndarray, u_a: np.ndarray, u_b: np.ndarray, horizon: int):
    """J(best sequence starting with u_a) - J(best sequence starting with u_b), per row (the
    rows of J hold the 7^horizon sequence costs, the first vector varying slowest)."""
    J = J.reshape(len(J), 7, 7 ** (horizon - 1)).min(axis=2)
    r = np.arange(len(J))
    return J[r, u_a] - J[r, u_b], J[r, u_b]


def _analyse(res: LockstepResult, X: np.ndarray, applied: np.ndarray, ref, fref) -> None:
    """``applied``: the vector both sides were told at each sample (features.applied_from_decisions)."""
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
        near = 0
        for k in ks:
            x_prev = X[k - 1] if k > 0 else np.zeros(8)
            J, beta = mpc_cost_bounds(model, opts, X[k], x_prev, int(applied[k]))
            Jr = res.dbg_ref[k]
            if opts.horizon >= 2:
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
        st["unexplained"] = int(len(ks) - near)
    else:  # float ANN
        model = ref.model
        Xm = feat.build(model.features, X, applied)
        bound = ann_logit_bounds(model, Xm, ref.tanh)
        err = np.abs(res.dbg_c - res.dbg_ref)
        st["logit_err_max"] = float(err.max()) if n else 0.0
        # a zero bound (the reference logit, exactly 0 in both) with a zero error counts as ratio 0
        ratio = np.divide(err, bound, out=np.where(err > 0, np.inf, 0.0), where=bound > 0)
        st["logit_bound_ratio_max"] = float(ratio.max()) if n else 0.0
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
