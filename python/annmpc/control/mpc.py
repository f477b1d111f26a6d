"""The paper's finite-set MPC (Algorithm 1), the expert that labels the training data.

Default behaviour reproduces the published labels exactly (see reference/README.md):
  * model: exact ZOH of the unloaded LC filter at Ts (x = [if; vc], io as a disturbance input);
  * io estimate: io(k) = if(k-1) - (C/Ts)(vc(k) - vc(k-1)), with if(-1) = vc(-1) = 0;
  * cost: |vref(k) - vc(k+1)|^2, one-step horizon, no delay, the first minimum wins;
  * the measured io is not used.
Options (all off by default, never silent):
  * ``delay_comp``: the vector chosen at k-1 is applied during [k, k+1) (a DSP's computation
    delay), so x(k+1) is predicted with it and the sequence is chosen from k+1: its first vector
    is applied during [k+1, k+2), its cost |vref(k+2) - vc(k+2)|^2 + |vref(k+3) - vc(k+3)|^2 ...;
  * ``horizon`` N = 1, 2 or 3: every one of the 7^N sequences (u1, .., uN) is costed, the first
    vector of the best is applied; level n of the search targets vref one step later than
    level n-1 (without delay compensation the paper's vref(k) at level 1, then vref(k+1), ...);
  * ``lambda_u`` [V^2] (default 0): a switching-effort term lambda_u * (number of inverter legs
    that change state) for every transition of the sequence, u0 -> u1 -> .. -> uN, where u0 is
    the controller's previous decision (``FSMPC.applied``; the zero vector 111 at k = 0). With
    delay compensation u0 is the vector applied during [k, k+1), from which u1 takes over at
    k+1; without it u0 is the vector applied during [k-1, k), which the inverter holds until u1
    takes over at k. Either way the first transition counted is the one the inverter makes;
  * ``measured_io`` replaces the estimate by the measured load current.
The cost of a sequence adds, level by level, |e_n|^2 = Re(e_n)^2 + Im(e_n)^2 and then the
switching term, in this floating-point order: J_1 = (Re^2 + Im^2) + sw_1, J_n = ((J_(n-1) +
Re^2) + Im^2) + sw_n. Ties: the first minimum in the sequence order u1*49 + u2*7 + u3 wins
(Algorithm 1's strict '<').

The search is a tree shared across sequences: level n holds the (..., 7, .., 7) predictions
computed once from level n-1. The same vectorised core (:func:`costs`, :func:`decide`) serves
the stateful controller, open-loop relabelling of recorded features and the lockstep batch of
the dataset, so they cannot disagree.
"""
from __future__ import annotations

import cmath
import math
import numbers
from dataclasses import asdict, dataclass

import numpy as np

from ..errors import ConfigError
from ..physics.discrete import zoh
from ..physics.params import SystemParams
from ..physics.vectors import N_VECTORS, SWITCH_COUNTS, ZERO_VECTOR, voltage_vectors

HORIZONS = (1, 2, 3)
LAMBDA_U_MAX = 1e6           # [V^2]: far above any useful weight; keeps the fixed-point cost format sane


@dataclass(frozen=True)
class MPCOptions:
    delay_comp: bool = False
    horizon: int = 1
    measured_io: bool = False
    lambda_u: float = 0.0     # switching effort [V^2 per leg that switches]

    def __post_init__(self) -> None:
        for name in ("delay_comp", "measured_io"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise ConfigError(f"MPC {name} must be true or false, got {getattr(self, name)!r}")
            object.__setattr__(self, name, bool(getattr(self, name)))
        h = self.horizon
        if isinstance(h, bool) or not isinstance(h, numbers.Integral) or int(h) not in HORIZONS:
            raise ConfigError(f"MPC horizon must be 1, 2 or 3, got {h!r}")
        object.__setattr__(self, "horizon", int(h))
        lam = self.lambda_u
        if isinstance(lam, bool) or not isinstance(lam, numbers.Real) or not 0.0 <= float(lam) <= LAMBDA_U_MAX:
            raise ConfigError(f"MPC lambda_u (switching effort) must be a number in 0 .. 1e6 V^2, "
                              f"got {lam!r}")
        object.__setattr__(self, "lambda_u", float(lam))

    @property
    def uses_applied(self) -> bool:
        """Whether the decision depends on the vector applied last (delay compensation or the
        switching term)."""
        return self.delay_comp or self.lambda_u != 0.0

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "MPCOptions":
        """The options of a recorded dict (a manifest's, a model's expert); other keys ignored."""
        return cls(**{k: d[k] for k in cls.__dataclass_fields__ if k in d})

    def describe(self) -> str:
        """'horizon 3, delay compensation, switching effort 10, measured io': what differs from the
        paper's expert, for people."""
        return (f"horizon {self.horizon}" + (", delay compensation" if self.delay_comp else "")
                + (f", switching effort {self.lambda_u:g}" if self.lambda_u else "")
                + (", measured io" if self.measured_io else ""))


_SWITCH_COUNTS = np.asarray(SWITCH_COUNTS, dtype=float)


def switch_costs(lambda_u: float) -> np.ndarray:
    """lambda_u * (legs that switch) for every transition a -> b, shape (7, 7)."""
    return lambda_u * _SWITCH_COUNTS


@dataclass(frozen=True)
class MPCModel:
    """Discrete prediction constants of one operating point (what the C generator bakes in).

    x(k+1) = [[a11, a12], [a21, a22]] x(k) + [b1, b2] vi + [d1, d2] io, applied to complex
    alpha-beta values (the model matrices are real, so alpha and beta decouple).
    """
    a11: float
    a12: float
    a21: float
    a22: float
    b1: float
    b2: float
    d1: float
    d2: float
    c_over_ts: float          # C / Ts of the io estimate [F/s]
    rot: complex              # vref(k+1) = rot * vref(k): exp(+-j w Ts) by the rotation sense
    vectors: tuple            # 7 complex inverter vectors [V]

    @classmethod
    def from_params(cls, p: SystemParams, *, L: float | None = None, C: float | None = None) -> "MPCModel":
        """Model of ``p``; ``L``/``C`` override the filter values the controller believes in
        (for mismatch studies), the plant keeps those of ``p``."""
        L = p.L if L is None else float(L)
        C = p.C if C is None else float(C)
        A = np.array([[-p.R_f / L, -1.0 / L], [1.0 / C, 0.0]])
        B = np.array([[1.0 / L, 0.0], [0.0, -1.0 / C]])      # columns: vi, io
        Ad, Bd = zoh(A, B, p.Ts)
        sense = 1.0 if p.rotation == "positive" else -1.0
        rot = complex(math.cos(p.omega * p.Ts), sense * math.sin(p.omega * p.Ts))
        return cls(float(Ad[0, 0]), float(Ad[0, 1]), float(Ad[1, 0]), float(Ad[1, 1]),
                   float(Bd[0, 0]), float(Bd[1, 0]), float(Bd[0, 1]), float(Bd[1, 1]),
                   C / p.Ts, rot, tuple(complex(v) for v in voltage_vectors(p.Vdc)))

    def predict(self, i_f, v_c, vi, io):
        """One-step prediction (works on scalars and broadcasting arrays)."""
        return (self.a11 * i_f + self.a12 * v_c + self.b1 * vi + self.d1 * io,
                self.a21 * i_f + self.a22 * v_c + self.b2 * vi + self.d2 * io)

    def predict_vc(self, i_f, v_c, vi, io):
        """The vc half of :meth:`predict` alone (the same operations, so the same bits): the last
        level of the search needs no current."""
        return self.a21 * i_f + self.a22 * v_c + self.b2 * vi + self.d2 * io

    def at_depth(self, level: int) -> "MPCModel":
        """The constants as they broadcast against level ``level`` of the search tree (scalars:
        the model itself; the dataset's BatchModel reshapes its per-row arrays)."""
        return self


def io_estimate(model: MPCModel, if_prev, vc_prev, vc):
    """The paper's eq. (9): io(k) ~ if(k-1) - (C/Ts)(vc(k) - vc(k-1))."""
    return if_prev - model.c_over_ts * (vc - vc_prev)


def costs(model: MPCModel, options: MPCOptions, i_f, v_c, io, vref, applied=None):
    """Cost of every sequence: shape (..., 7) for horizon 1, (..., 7, 7) for 2, (..., 7, 7, 7) for 3
    (axis n-1 of the trailing ones = the vector at level n; see the module docstring).

    ``applied`` (index array or int) is the vector applied last (``FSMPC.applied``); needed only
    with delay compensation or a switching term.
    """
    V = np.asarray(model.vectors)
    i_f, v_c, io, vref = (np.asarray(a)[..., None] for a in (i_f, v_c, io, vref))
    if options.uses_applied and applied is None:
        raise ValueError("delay compensation and the switching term need the applied vector")
    if options.delay_comp:
        vi0 = V[np.asarray(applied)][..., None]
        i_f, v_c = model.predict(i_f, v_c, vi0, io)
        target = vref * model.rot ** 2        # vref(k+2) for vc(k+2)
    else:
        target = vref                          # the paper: vref(k) for vc(k+1)
    sw = switch_costs(options.lambda_u) if options.lambda_u else None
    h = options.horizon
    J = None
    for level in range(1, h + 1):
        m = model.at_depth(level)
        if level > 1:                          # one more axis: the vector of this level
            i_f, v_c, io = i_f[..., None], v_c[..., None], io[..., None]
            target = target[..., None] * m.rot
        if level < h:
            i_f, v_c = m.predict(i_f, v_c, V, io)
        else:
            v_c = m.predict_vc(i_f, v_c, V, io)
        e = target - v_c
        J = e.real ** 2 + e.imag ** 2 if J is None else J[..., None] + e.real ** 2 + e.imag ** 2
        if sw is not None:                     # transition from the previous level's vector
            J = J + (sw[np.asarray(applied)] if level == 1 else sw)
    return J


def decide(model: MPCModel, options: MPCOptions, i_f, v_c, io, vref, applied=None):
    """Index of the first vector of the best sequence (first minimum wins, as Algorithm 1's
    strict '<', in sequence order u1*49 + u2*7 + u3)."""
    J = costs(model, options, i_f, v_c, io, vref, applied)
    h = options.horizon
    flat = J.reshape(J.shape[:J.ndim - h] + (N_VECTORS ** h,))
    return np.argmin(flat, axis=-1) // N_VECTORS ** (h - 1)


class FSMPC:
    """Stateful FS-MPC controller: ``step(x8)`` with x8 in the input order of README "Conventions"."""

    kind = "fsmpc"

    def __init__(self, params: SystemParams, options: MPCOptions = MPCOptions(), *,
                 model_L: float | None = None, model_C: float | None = None):
        self.params = params
        self.options = options
        self.model = MPCModel.from_params(params, L=model_L, C=model_C)
        self.name = "mpc"
        # The one-step search without delay compensation, on Python scalars (see _scalar_step).
        self._scalar = options.horizon == 1 and not options.delay_comp
        m = self.model
        self._b2V = tuple(m.b2 * v for v in m.vectors)
        self._sw = tuple(tuple(float(c) for c in row) for row in switch_costs(options.lambda_u)) \
            if options.lambda_u else None
        self.reset()

    def reset(self) -> None:
        self.if_prev = 0j
        self.vc_prev = 0j
        self.applied = ZERO_VECTOR
        self.last_costs = None

    def step(self, x) -> int:
        i_f = complex(x[0], x[1])
        v_c = complex(x[2], x[3])
        vref = complex(x[6], x[7])
        if self.options.measured_io:
            io = complex(x[4], x[5])
        else:
            io = io_estimate(self.model, self.if_prev, self.vc_prev, v_c)
        if self._scalar and cmath.isfinite(i_f + v_c + io + vref):
            u = self._scalar_step(i_f, v_c, io, vref)
        else:
            J = costs(self.model, self.options, i_f, v_c, io, vref, self.applied)
            self.last_costs = J
            u = int(np.argmin(J)) // N_VECTORS ** (self.options.horizon - 1)
        self.if_prev, self.vc_prev = i_f, v_c
        self.applied = u
        return u

    def _scalar_step(self, i_f: complex, v_c: complex, io: complex, vref: complex) -> int:
        """:func:`costs` and the first-minimum choice for horizon 1 without delay compensation,
        on Python scalars: one closed-loop step costs a third of the array form's time.

        The same values, bit for bit, for finite inputs: the operations are the array form's, in
        its order (vc(k+1) = ((a21 if + a22 vc) + b2 V_j) + d2 io; e = vref - vc(k+1);
        J_j = (Re e^2 + Im e^2) + sw), and each is exact whichever way it is evaluated: the
        model constants are real, so a product of a real and a complex number is two rounded
        real products (numpy's complex kernel, FMA or not, adds the exact zero products of the
        promoted 0j), sums are component-wise and squares are x * x. Only the signs of zero
        components may differ, and squares remove them. Non-finite inputs take the array form
        (``step`` checks); a cost that overflows (inputs near 1e154 and beyond) is inf in both
        forms, and the choice is then np.argmin's. A test compares both forms on
        random states and options, overflowing ones included.
        """
        m = self.model
        s = m.a21 * i_f + m.a22 * v_c
        t = m.d2 * io
        J = [(e := vref - ((s + bv) + t)).real * e.real + e.imag * e.imag for bv in self._b2V]
        if self._sw is not None:
            J = [c + w for c, w in zip(J, self._sw[self.applied])]
        self.last_costs = J
        if math.isfinite(sum(J)):
            return J.index(min(J))               # the first minimum wins, as np.argmin
        return int(np.argmin(J))                 # overflow: as numpy orders inf (and NaN)

    def sync(self, u: int) -> None:
        """The vector really applied, when another controller chose it (a SIL run): delay
        compensation and the switching term start from it."""
        self.applied = int(u)


def label_features(features: np.ndarray, params: SystemParams,
                   options: MPCOptions = MPCOptions(), applied=None) -> np.ndarray:
    """Recompute the expert's labels of one recorded run, vectorised over its columns.

    ``features`` has shape (8, N) (the order of README "Conventions", columns = consecutive samples from k = 0).
    Delay compensation and the switching term need the vector the controller held at each
    sample (``FSMPC.applied``: the decision of k-1, the zero vector 6 at k = 0). Without
    ``applied`` it is the expert's own previous label (the expert drove the run), resolved
    sample by sample. With ``applied`` (shape (N,): the vectors of the controller that actually
    ran, e.g. a network in DAgger; with ``simulate.run(computation_delay=True)`` that is
    ``res.applied``, the vector applied during [k, k+1)), every column is labelled at once.
    """
    X = np.asarray(features, dtype=float)
    if X.ndim != 2 or X.shape[0] < 8:
        raise ValueError(f"features must have shape (8, N), got {X.shape}")
    if applied is not None:
        applied = np.asarray(applied)
        if applied.shape != (X.shape[1],) or applied.dtype.kind not in "iu" or \
                (applied.size and (applied.min() < 0 or applied.max() >= N_VECTORS)):
            raise ValueError(f"applied must hold {X.shape[1]} vector indices 0..6")
    model = MPCModel.from_params(params)
    i_f = X[0] + 1j * X[1]
    v_c = X[2] + 1j * X[3]
    vref = X[6] + 1j * X[7]
    if options.measured_io:
        io = X[4] + 1j * X[5]
    else:
        if_prev = np.concatenate(([0j], i_f[:-1]))
        vc_prev = np.concatenate(([0j], v_c[:-1]))
        io = io_estimate(model, if_prev, vc_prev, v_c)
    if not options.uses_applied or applied is not None:
        return decide(model, options, i_f, v_c, io, vref, applied).astype(np.int64)
    out = np.empty(X.shape[1], dtype=np.int64)
    prev = ZERO_VECTOR
    for k in range(X.shape[1]):
        prev = int(decide(model, options, i_f[k], v_c[k], io[k], vref[k], prev))
        out[k] = prev
    return out
