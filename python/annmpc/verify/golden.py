"""Golden vectors of the porting kit's self-test (``annmpc_golden.h``), computed by the Python
references -- the bit-exact integer emulations for fixed point, the float64 references for
float32 -- never copied from C output.

Where the inputs come from: closed-loop runs of the firmware's plant with the controller kind's
float design closing the loop (FS-MPC, the ANN in float64):

* ``startup``   the first samples of a resistive run (10 ohm; plant at rest, reference on);
* ``steady``    the same run after 40 ms (two fundamental cycles at 50 Hz);
* ``rectifier`` a diode-bridge run (60 ohm, 300 uF) after 10 ms (DC capacitor charging, current spikes);
* ``limits_inside`` / ``limits_beyond``: the steady segment with every input pair scaled so that
  its peak sits at 0.98 / 1.05 x the controller's declared range (manifest ``input_range``), so
  the fixed-point clamps are exercised just inside and just beyond them.

Every segment starts from ``PREFIX_init`` (the self-test re-initialises the controller), and the
expected values are those of the reference stepped from reset over that segment, exactly as the
C is. Fixed point: decision and the whole integer debug array (logits / costs) must be equal.
float32: the decision must be equal and every debug value within its float32 rounding bound
(:func:`roundoff.debug_bounds`, plus the rounding of the stored value). A float32 step whose
decision is a near tie (another candidate within the bounds) is left out: the segment is cut
there and a new one starts after it (the C's state after a tie resolved the other way would
differ). Debug arrays longer than ``FULL_DEBUG_MAX`` are checked compactly: an FNV-1a hash of
the integers (fixed), the sum with its bound (float32).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..physics.loads import Rectifier, Resistive
from ..physics.params import SystemParams
from ..physics.simulate import run
from .cbuild import quantise
from .lockstep import _Side
from .references import design_controller, references_for
from .roundoff import U32, debug_bounds

STEPS = 256                      # golden steps per controller (default)
FULL_DEBUG_MAX = 16              # longer debug arrays: hash (fixed) / sum (float32)
STEADY_T = 0.04
RECTIFIER_T = 0.01
LOADS = {"linear": Resistive(10.0), "rectifier": Rectifier(60.0, 300e-6)}
LIMITS = (("limits_inside", 0.98), ("limits_beyond", 1.05))
LABELS = ("startup", "steady", "rectifier") + tuple(lab for lab, _ in LIMITS)
SENSE = {"fsmpc": np.argmin, "ann": np.argmax}      # how a kind picks its best debug entry


@dataclass
class GoldenSet:
    """One controller's golden vectors, as the C tables hold them."""
    name: str
    kind: str
    arithmetic: str
    mode: str                    # full | hash | sum
    debug_length: int
    inputs: np.ndarray           # (N, 8): int64 (fixed) or float32 values (float)
    segments: list               # [{"label", "first", "count"}]
    decisions: np.ndarray        # (N,)
    debug: np.ndarray            # full: (N, L); hash: (N,) uint32; sum: (N,) float64
    bound: np.ndarray | None     # float32 only: (N, L) or (N,), stored rounding included
    ties_left_out: int

    @property
    def steps(self) -> int:
        return int(len(self.decisions))

    @property
    def c28x_words(self) -> int:
        """Size of its tables on the C28x, in 16-bit words (uint16 1 word; int32, uint32, float 2)."""
        n = self.steps
        words = 2 * len(self.segments) + 2 * int(np.size(self.inputs)) + n
        if self.mode == "full":
            words += 2 * int(np.size(self.debug)) + (0 if self.bound is None else 2 * int(np.size(self.bound)))
        else:                   # hash: one uint32 per step; sum: the float sum and its bound
            words += 2 * n * (1 if self.mode == "hash" else 2)
        return words

    def summary(self) -> dict:
        return {"steps": self.steps, "mode": self.mode, "debug_length": self.debug_length,
                "ties_left_out": self.ties_left_out, "segments": self.segments, "c28x_words": self.c28x_words}


def recordings(params: SystemParams, model, mpc_options, kinds, steps: int = STEPS) -> dict:
    """{kind: {"linear": inputs, "rectifier": inputs}} of the closed-loop runs (see module doc),
    each just long enough for its segments."""
    out = {}
    span = (steps // len(LABELS) + 2) * params.Ts
    for kind in sorted(set(kinds)):
        p = _kind_params(params, model, kind)
        out[kind] = {name: run(p, load, design_controller(kind, model, p, mpc_options), t0 + span).inputs
                     for (name, load), t0 in zip(LOADS.items(), (STEADY_T, RECTIFIER_T))}
    return out


def _kind_params(params: SystemParams, model, kind: str) -> SystemParams:
    """The ANN runs with the reference rotation it was trained on (as the SIL does)."""
    rot = getattr(model, "rotation", None) if kind == "ann" else None
    return params.with_(rotation=rot) if rot else params


def segments_for(rec: dict, params: SystemParams, input_range, steps: int = STEPS) -> list:
    """[(label, inputs)] of one controller: ``steps`` samples split over :data:`LABELS`."""
    n = steps // len(LABELS)
    n0 = steps - n * (len(LABELS) - 1)
    k, kr = int(round(STEADY_T / params.Ts)), int(round(RECTIFIER_T / params.Ts))
    lin, rect = rec["linear"], rec["rectifier"]
    steady = lin[k:k + n]
    out = [("startup", lin[:n0]), ("steady", steady), ("rectifier", rect[kr:kr + n])]
    r = np.asarray(input_range, dtype=float)
    for label, f in LIMITS:
        X = steady.copy()
        for a in range(0, 8, 2):
            peak = np.abs(X[:, a:a + 2]).max()
            if peak > 0:
                X[:, a:a + 2] *= f * min(r[a], r[a + 1]) / peak
        out.append((label, X))
    return out


def _evaluate(ref, X, XI):
    """(decisions, debug) of ``ref`` stepped from reset over X (XI: the integers, fixed point):
    the lockstep's own side mechanism, batch-evaluated where the reference can."""
    # a network fed its own previous decision must run step by step (the batch needs the sequence)
    side = _Side(ref, "ref", deferred=not getattr(getattr(ref, "state", None), "needs_applied", False))
    side.reset()
    if not side.deferred:
        for k in range(len(X)):
            side.step(X[k], None if XI is None else XI[k])
    return side.finish(X, XI, None)


def _ties(kind: str, dbg: np.ndarray, bound: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Steps where a candidate of another first vector lies within the float32 bounds of the best."""
    L = dbg.shape[1]
    first = np.arange(L) // (L // 7)                 # the vector each debug entry starts with
    r = np.arange(len(dbg))
    best = SENSE[kind](dbg, axis=1)
    near = np.abs(dbg - dbg[r, best][:, None]) <= bound + bound[r, best][:, None]
    return np.any(near & (first[None, :] != u[:, None]), axis=1)


def _round_up32(b) -> np.ndarray:
    f = np.asarray(b, dtype=np.float64).astype(np.float32)
    return np.where(f.astype(np.float64) < b, np.nextafter(f, np.float32(np.inf)), f)


def fnv1a(values) -> int:
    """FNV-1a (32-bit) over the little-endian bytes of int32 values (annmpc_selftest.c's hash)."""
    h = 0x811C9DC5
    for v in values:
        u = int(v) & 0xFFFFFFFF
        for sh in (0, 8, 16, 24):
            h = ((h ^ ((u >> sh) & 0xFF)) * 0x01000193) & 0xFFFFFFFF
    return h


def golden_for(ctx: dict, entry: dict, segs: list, model, params: SystemParams, mpc_options,
               tanh: str = "table") -> GoldenSet:
    """Evaluate the reference of one controller over its segments (ties cut out, see module doc)."""
    kind, fixed = ctx["kind"], ctx["arithmetic"] == "fixed"
    p = _kind_params(params, model, kind)
    ref = references_for(ctx, model if kind == "ann" else None, p, mpc_options, tanh)[0]
    scales = [i["scale"] for i in entry["inputs"]]
    ins, dec, dbg, bnd, seg_out, ties = [], [], [], [], [], 0
    for label, X in segs:
        # float32 C sees the inputs rounded to float32: so does its reference
        pieces = [np.asarray(X, float) if fixed else np.asarray(X, np.float32).astype(np.float64)]
        while pieces:
            Xs = pieces.pop()
            if len(Xs) == 0:
                continue
            XI = np.array([quantise(x, scales) for x in Xs], dtype=np.int64) if fixed else None
            u, d = _evaluate(ref, Xs, XI)
            b = None
            if not fixed:
                b = debug_bounds(ref, Xs, u)
                t = np.flatnonzero(_ties(kind, d, b, u))
                if len(t):
                    ties += 1
                    pieces.append(Xs[t[0] + 1:])
                    Xs, u, d, b = Xs[:t[0]], u[:t[0]], d[:t[0]], b[:t[0]]
                    if len(Xs) == 0:
                        continue
            seg_out.append({"label": label, "first": int(sum(len(a) for a in ins)), "count": int(len(Xs))})
            ins.append(XI if fixed else Xs.astype(np.float32))
            dec.append(u)
            dbg.append(d)
            if b is not None:
                bnd.append(b)
    inputs = np.concatenate(ins)
    u = np.concatenate(dec).astype(np.int64)
    D = np.concatenate(dbg)
    L = D.shape[1]
    mode = "full" if L <= FULL_DEBUG_MAX else ("hash" if fixed else "sum")
    bound = None
    if fixed:
        if np.any(np.abs(D) > 2**31):
            raise ValueError(f"{ctx['prefix']}: a debug value does not fit int32")
        debug = D.astype(np.int64) if mode == "full" else np.array([fnv1a(row) for row in D], dtype=np.uint32)
    else:
        B = np.concatenate(bnd)
        if mode == "full":
            debug = D
            bound = _round_up32((B + 2 * U32 * np.abs(D)) * (1 + 4 * U32))
        else:
            debug = D.sum(axis=1)
            bound = _round_up32((B.sum(axis=1) + (L + 2) * U32 * np.abs(D).sum(axis=1)) * (1 + 4 * U32))
    return GoldenSet(ctx["prefix"], kind, ctx["arithmetic"], mode, int(L), inputs, seg_out, u, debug, bound, ties)


def golden_sets(bundle, model, params: SystemParams, opts, steps: int = STEPS) -> list:
    """Golden vectors of every controller of a codegen.firmware.Bundle."""
    entries = {e["name"]: e for e in bundle.manifest["controllers"]}
    rec = recordings(params, model, opts.mpc, [c["kind"] for c in bundle.contexts], steps)
    out = []
    for c in bundle.contexts:
        e = entries[c["prefix"]]
        segs = segments_for(rec[c["kind"]], params, e["input_range"], steps)
        out.append(golden_for(c, e, segs, model, params, opts.mpc, opts.tanh))
    return out


MODEL_COPY = "model.json"          # the network, copied into the folder it was generated into


def generate_firmware(model, params: SystemParams, out_dir, opts=None, *, model_sha256: str = "",
                      extra: dict | None = None, steps: int = STEPS, model_path=None) -> dict:
    """``make firmware``: the controllers (codegen.firmware.build), their golden vectors, the
    self-test, the PIL target and the board header, written in one atomic step. With
    ``model_path`` the model file is copied in as model.json (byte for byte, so its sha256 is the
    manifest's) and the manifest names that copy: the folder is self-contained."""
    from pathlib import Path

    from ..codegen import firmware as fwm
    from ..codegen import porting
    opts = opts or fwm.FirmwareOptions()
    if model_path is not None:
        extra = {**(extra or {}), "model_file": MODEL_COPY, "model_source": str(model_path)}
    bundle = fwm.build(model, params, opts, model_sha256=model_sha256, extra=extra)
    sets = golden_sets(bundle, model, params, opts, steps)
    porting.add_porting_kit(bundle, sets)
    if model_path is not None:
        bundle.files[MODEL_COPY] = Path(model_path).read_bytes().decode("utf-8")
    return fwm.write(bundle, out_dir)
