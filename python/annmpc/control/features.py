"""The network's inputs ("features"): what an ANN controller computes from the 8 measurements it
receives each period and the little it remembers, in Python and in the generated C alike.

Vocabulary (a model lists any of these, in its own order, each at most once):

* the 8 measurements of README "Conventions" at sample k: ``if_alpha ... vref_beta``;
* the same 8 one sample earlier, ``<name>_prev`` (zeros at k = 0);
* the switch states of the vector being applied, ``sa_applied``, ``sb_applied``, ``sc_applied``
  (0 or 1 each): the controller's previous decision, which a DSP applies during the current
  period because it applies each decision one period late (the zero vector 111 at k = 0).

The last two groups live in the controller's state (the previous sample, the applied vector), so the C ABI stays
``step(state, in[8])``. The applied vector enters through its switch states rather than its
alpha-beta voltage: the voltage is (2/3) Vdc (Sa + a Sb + a^2 Sc), linear in them, so nothing the
network needs is lost and its C does not depend on Vdc.
"""
from __future__ import annotations

import numpy as np

from ..errors import ConfigError
from ..physics.simulate import INPUT_NAMES
from ..physics.vectors import SWITCH_STATES, ZERO_VECTOR

PREV_NAMES = tuple(f"{n}_prev" for n in INPUT_NAMES)
APPLIED_NAMES = ("sa_applied", "sb_applied", "sc_applied")
VOCABULARY = INPUT_NAMES + PREV_NAMES + APPLIED_NAMES

PAPER_8 = INPUT_NAMES                                  # the paper's network
WITH_PREV_16 = INPUT_NAMES + PREV_NAMES                # + the previous sample (--delay-features)
HARDWARE_19 = INPUT_NAMES + PREV_NAMES + APPLIED_NAMES  # + the vector being applied


def source(name: str) -> tuple:
    """('in', i) | ('prev', i) | ('applied', leg) of a feature name."""
    if name in INPUT_NAMES:
        return "in", INPUT_NAMES.index(name)
    if name in PREV_NAMES:
        return "prev", PREV_NAMES.index(name)
    if name in APPLIED_NAMES:
        return "applied", APPLIED_NAMES.index(name)
    raise ConfigError(f"unknown feature {name!r} (known: the 8 inputs, <input>_prev, "
                      f"{', '.join(APPLIED_NAMES)})")


def validate(features) -> tuple:
    feats = tuple(str(f) for f in features)
    if not feats:
        raise ConfigError("a model needs at least one input feature")
    for f in feats:
        source(f)
    dup = sorted({f for f in feats if feats.count(f) > 1})
    if dup:
        raise ConfigError(f"feature(s) listed twice: {', '.join(dup)}")
    return feats


def needs_prev(features) -> bool:
    return any(f in PREV_NAMES for f in features)


def needs_applied(features) -> bool:
    return any(f in APPLIED_NAMES for f in features)


SWITCH_TABLE = np.asarray(SWITCH_STATES, dtype=np.int64)     # (7, 3): [Sa Sb Sc] of each vector index


def previous_rows(X) -> np.ndarray:
    """Rows of one run shifted by one sample: row k holds row k-1 (zeros at k = 0)."""
    X = np.asarray(X)
    prev = np.zeros_like(X)
    prev[1:] = X[:-1]
    return prev


def build(features, X8, applied=None, *, one=1.0) -> np.ndarray:
    """Network inputs of one run: ``X8`` (N, 8) rows of consecutive samples from reset, ``applied``
    (N,) the vector being applied at each sample (the controller's previous decision; needed only
    when a feature asks for it). Switch states are ``one`` when on (65536 for the Q16 fixed ABI).
    Returns (N, len(features)) of X8's dtype."""
    X8 = np.asarray(X8)
    if X8.ndim != 2 or X8.shape[1] < 8:
        raise ValueError(f"X8 must have shape (N, 8), got {X8.shape}")
    X8 = X8[:, :8]
    cols = []
    prev = None
    S = None
    for f in features:
        kind, i = source(f)
        if kind == "in":
            cols.append(X8[:, i])
        elif kind == "prev":
            if prev is None:
                prev = previous_rows(X8)
            cols.append(prev[:, i])
        else:
            if S is None:
                if applied is None:
                    raise ValueError("this model's inputs include the applied vector: pass `applied`")
                a = np.asarray(applied, dtype=np.int64)
                if a.shape != (len(X8),):
                    raise ValueError(f"applied must have shape ({len(X8)},), got {a.shape}")
                S = SWITCH_TABLE[a].astype(X8.dtype) * X8.dtype.type(one)
            cols.append(S[:, i])
    return np.stack(cols, axis=1) if cols else np.zeros((len(X8), 0), X8.dtype)


def applied_from_decisions(decisions) -> np.ndarray:
    """The vector being applied at each sample when every decision is applied one period late
    (or simply: the previous decision): the zero vector first, then decision k-1."""
    d = np.asarray(decisions, dtype=np.int64)
    out = np.empty_like(d)
    if len(d):
        out[0] = ZERO_VECTOR
        out[1:] = d[:-1]
    return out


class FeatureState:
    """What a stateful controller remembers for its features: the previous 8 inputs and the vector
    being applied (its own last decision, or the one :meth:`sync` says was really applied)."""

    def __init__(self, features, dtype=float, one=1.0):
        self.features = tuple(features)
        self.dtype, self.one = dtype, one
        # where each feature is in [x8 (8), prev (8), switch states (3)]: looked up once
        offset = {"in": 0, "prev": 8, "applied": 16}
        self._index = np.array([offset[k] + i for k, i in (source(f) for f in self.features)], dtype=np.intp)
        self.reset()

    @property
    def needs_applied(self) -> bool:
        return needs_applied(self.features)

    def reset(self) -> None:
        self.prev = np.zeros(8, dtype=self.dtype)
        self.applied = ZERO_VECTOR

    def inputs(self, x8) -> np.ndarray:
        """The network inputs for this sample's measurements (does not advance the state)."""
        x8 = np.asarray(x8, dtype=self.dtype)[:8]
        S = (SWITCH_TABLE[self.applied] * self.one).astype(self.dtype)
        return np.concatenate((x8, self.prev, S))[self._index]

    def advance(self, x8, decision: int) -> None:
        self.prev = np.asarray(x8, dtype=self.dtype)[:8].copy()
        self.applied = int(decision)
