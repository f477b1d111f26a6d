"""The ``hardware`` profile: the network a DSP runs, trained for the firmware's own plant.

A DSP applies the decision computed from the samples of period k at k+1, so the expert is the
delay-compensated FS-MPC (it predicts x(k+1) with the vector being applied, then chooses for
k+2) at horizon 1, 2 or 3, and the plant of every training run applies each decision one period
late. The network is trained for one plant (its Ts, L, C, Vdc, f) over that plant's operating
envelope, and its inputs are what the expert's decision depends on: the 8 measurements, the
previous sample's filter current and voltage (the expert estimates io from them) and the switch
states of the vector being applied (FEATURE_SETS["expert"], 13 inputs; "full" adds io and vref
at k and the whole previous sample, 19 inputs, without a measurable gain). For horizon 1 the expert's decision is an argmax of
affine functions of exactly those inputs, so a small network can be near-exact.

The envelope (:func:`envelope`): references at 25, 50, 75 and 100 % of the rated amplitude
(the plant's Vref), each with no load, resistive loads from the rated resistance to 30 times it,
two RL loads (power factor 0.9) and two diode bridges, every run a start-up from rest, plus load
steps (no load -> rated and back) at each reference.

Data (:func:`train_hardware`): the expert's closed-loop trajectories over the envelope, then
DAgger rounds (Ross, Gordon, Bagnell, AISTATS 2011): the current network drives the plant (with
the one-period delay), the states it visits are labelled by the expert (the expert's decision
for the same measurements, previous sample and applied vector), added to the data, and the
network is trained again. The split is by trajectory: held-out conditions (validation, test) are
never trained on, in any round; ``test_accuracy`` is the network against its expert on the
expert's own trajectories of the test conditions. Targets: the expert's decisions, or (soft) also
its preference among all 7 vectors from its costs (:func:`first_costs`, :func:`soft_targets`).
The defaults by horizon (:data:`DEFAULT_TRAINING`): h1 and h2 one DAgger round on the decisions;
h3 12 units on soft targets, trained long, on the expert's data alone.
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass

import numpy as np

from ..control import features as feat
from ..control.mpc import MPCModel, MPCOptions, costs, io_estimate, label_features
from ..errors import ConfigError
from ..physics.conditions import Condition
from ..physics.loads import RL, OpenCircuit, Rectifier, Resistive
from ..physics.params import SystemParams

FEATURE_SETS = {
    # what the delay-compensated expert's decision depends on: if, vc, vref at k, if and vc at k-1
    # (its io estimate), the switch states of the vector being applied
    "expert": feat.INPUT_NAMES[:4] + feat.INPUT_NAMES[6:] + feat.PREV_NAMES[:4] + feat.APPLIED_NAMES,
    # the 8 measurements, the same 8 at k-1 and the applied vector (io and vref at k-1 as well)
    "full": feat.HARDWARE_19,
}
DEFAULT_FEATURES = "expert"
VREF_FRACTIONS = (0.25, 0.5, 0.75, 1.0)
R_MULTIPLES = (1.0, 1.5, 2.0, 3.0, 5.0, 10.0, 30.0)
RL_PF = 0.9
DEFAULT_RATED_R = 10.0          # ohm: the paper's Table II load
# Training by horizon, chosen by measurement (test accuracy on held-out trajectories, 13 inputs;
# "other plant" = Ts 28u L 3m C 45u Vdc 510 Vref 220).
# h1 (goal 0.99): 8 units, 1 DAgger round: 0.9987 on the default plant, 0.9967 on the other.
# h2 (no goal of its own, held to h1's 0.99), 1 DAgger round: 10 units 0.9897, 11 0.9911 (seed 1:
#   0.9903), 12 0.9918 on the default plant, 11 0.9907 and 12 0.9893 on the other: 11.
# h3 (goal 0.97): with the expert's decisions alone and the defaults of h1/h2 (patience 6, 1,000
#   epochs) 12 units 0.969, 16 0.975, 24 0.979 (seed 1 0.977; other plant 16 0.969, 24 0.978), so
#   h3 had 24 units, which fit no C28x budget (worst 1,754 / 1,184 / 1,868 cycles). At 12 units
#   (the largest whose q16 and q32 C fit) longer training lifts that (patience 30, 1,000 epochs:
#   0.9775; 200-300 / 4,000-5,000: 0.9814, seed 1 0.9747, other plant 0.9689, expert data only),
#   and soft targets from the expert's costs lift the hard cases: 0.9814, seed 1 0.9739, other
#   plant 0.9758 (expert data only); with a DAgger round 0.9804 / other plant 0.9778 at twice the
#   time (10-12 min cold here), so h3 trains on the expert's data alone.
DEFAULT_TRAINING = {
    1: {"hidden": 8, "targets": "hard", "max_fail": 6, "epochs": 1000, "dagger_rounds": 1},
    2: {"hidden": 11, "targets": "hard", "max_fail": 6, "epochs": 1000, "dagger_rounds": 1},
    3: {"hidden": 12, "targets": "soft", "max_fail": 200, "epochs": 5000, "dagger_rounds": 0},
}
RUN_T = 0.1                     # s per envelope run (5 cycles at 50 Hz: start-up and steady state)
# Training targets (--targets): "hard" = the expert's decisions (cross-entropy); "soft" adds the
# expert's preference among all 7 first vectors: the loss gains SOFT_ALPHA x KL(q || network), q =
# softmax(-(J - min J) / T) over the cost J of each first vector's best sequence, T = SOFT_T_REL x
# the median gap between the best and the second best first vector on the training rows.
TARGETS = ("hard", "soft")
SOFT_ALPHA = 1.0
SOFT_T_REL = 0.25


@dataclass(frozen=True)
class HardwareSpec:
    """Everything that determines a hardware network (and so its cache key).

    The training settings left None (hidden, dagger_rounds, max_fail, epochs, targets) keep None
    and follow the horizon's DEFAULT_TRAINING: read them resolved from :attr:`training`, so
    ``dataclasses.replace(spec, horizon=3)`` gets horizon 3's defaults, not horizon 1's. Two specs
    are the same network when their ``to_dict()`` (the cache key's input) are equal; ``==`` compares
    the fields as given, so a default left out and the same value given compare unequal."""
    params: SystemParams                 # the firmware's plant; Vref = the rated amplitude
    horizon: int = 1
    lambda_u: float = 0.0
    rated_R: float = DEFAULT_RATED_R
    # None: the horizon's DEFAULT_TRAINING (spec.training holds the resolved values)
    hidden: int | None = None
    dagger_rounds: int | None = None
    seed: int = 0
    max_fail: int | None = None          # early stopping: validation failures in a row
    epochs: int | None = None            # the most SCG epochs of one training
    t_run: float = RUN_T
    small: bool = False                  # a reduced envelope (tests, quick looks)
    features: str = DEFAULT_FEATURES     # a key of FEATURE_SETS
    targets: str | None = None           # a value of TARGETS

    def __post_init__(self) -> None:
        if self.horizon not in (1, 2, 3):
            raise ConfigError(f"--horizon must be 1, 2 or 3, got {self.horizon!r}")
        if not (math.isfinite(self.lambda_u) and self.lambda_u >= 0):
            raise ConfigError(f"--lambda-u must be >= 0, got {self.lambda_u!r}")
        if not (math.isfinite(self.rated_R) and 1e-3 <= self.rated_R <= 1e6):
            raise ConfigError(f"--rated-R must be in [1 mohm, 1 Mohm], got {self.rated_R!r}")
        tr = self.training
        if not (isinstance(tr["hidden"], int) and 1 <= tr["hidden"] <= 256):
            raise ConfigError(f"--hidden must be 1..256 for a hardware network, got {tr['hidden']!r}")
        if not (isinstance(tr["dagger_rounds"], int) and 0 <= tr["dagger_rounds"] <= 10):
            raise ConfigError(f"--dagger-rounds must be 0..10, got {tr['dagger_rounds']!r}")
        if not (isinstance(tr["max_fail"], int) and 1 <= tr["max_fail"] <= 1000):
            raise ConfigError(f"--max-fail must be 1..1000, got {tr['max_fail']!r}")
        if not (isinstance(tr["epochs"], int) and 1 <= tr["epochs"] <= 100_000):
            raise ConfigError(f"--epochs must be 1..100000, got {tr['epochs']!r}")
        if not 0.04 <= self.t_run <= 2.0:
            raise ConfigError(f"envelope runs must last 0.04..2 s, got {self.t_run!r}")
        if tr["targets"] not in TARGETS:
            raise ConfigError(f"--targets must be one of {', '.join(TARGETS)}, got {tr['targets']!r}")
        if self.features not in FEATURE_SETS:
            raise ConfigError(f"--features must be one of {', '.join(FEATURE_SETS)}, got {self.features!r}")

    @property
    def training(self) -> dict:
        """The training settings, resolved: each one given, or else the horizon's default
        (DEFAULT_TRAINING's keys: hidden, targets, max_fail, epochs, dagger_rounds)."""
        return {k: (v if getattr(self, k) is None else getattr(self, k))
                for k, v in DEFAULT_TRAINING[self.horizon].items()}

    @property
    def feature_names(self) -> tuple:
        return FEATURE_SETS[self.features]

    def expert(self) -> MPCOptions:
        return MPCOptions(delay_comp=True, horizon=self.horizon, lambda_u=self.lambda_u)

    def expert_dict(self) -> dict:
        return {"kind": "fsmpc", **self.expert().to_dict()}

    def to_dict(self) -> dict:
        d = asdict(self)
        d["params"] = self.params.to_dict()
        d.update(self.training)             # resolved: a default given or left out is one network
        return d

    def dataset_key(self) -> dict:
        """What the expert's data depends on (not the network size, seed or DAgger)."""
        d = self.to_dict()
        for k in ("hidden", "dagger_rounds", "seed", "features", "max_fail", "epochs", "targets"):
            d.pop(k)
        return d


def envelope(spec: HardwareSpec) -> list:
    """The operating envelope of the firmware's plant as conditions (see the module docstring)."""
    p, R0, T = spec.params, spec.rated_R, spec.t_run
    x_rl = math.tan(math.acos(RL_PF))                       # X / R at power factor 0.9
    loads = [("open", OpenCircuit())] + [(f"R{m:g}", Resistive(R0 * m)) for m in R_MULTIPLES]
    loads += [(f"RL{m:g}", RL(R0 * m, x_rl * R0 * m / p.omega)) for m in (1.0, 2.0)]
    # diode bridges drawing about half and a quarter of the rated power: P_dc ~ (sqrt(3) Vref)^2 / R_nl
    loads += [("rect4", Rectifier(4.0 * R0, 300e-6)), ("rect8", Rectifier(8.0 * R0, 1000e-6))]
    fractions = VREF_FRACTIONS
    if spec.small:
        loads = [loads[0], loads[1], loads[4], loads[8]]
        fractions = (0.5, 1.0)
    out = []
    for fr in fractions:
        pf = p.with_(Vref=p.Vref * fr)
        for name, ld in loads:
            out.append(Condition(f"{int(round(100 * fr))}%-{name}", pf, ld, T))
        out.append(Condition(f"{int(round(100 * fr))}%-step-on", pf, OpenCircuit(), T,
                             steps=((T / 2, Resistive(R0)),)))
        if not spec.small:
            out.append(Condition(f"{int(round(100 * fr))}%-step-off", pf, Resistive(R0), T,
                                 steps=((T / 2, OpenCircuit()),)))
    return out


def split_conditions(n: int, seed: int) -> tuple:
    """Condition indices for (train, validation, test): 70 / 15 / 15 of the trajectories, by a
    seeded permutation, at least one each."""
    if n < 3:
        raise ConfigError("the envelope needs at least 3 conditions to hold some out")
    perm = np.random.default_rng([seed, 7]).permutation(n)
    n_te = max(1, int(round(0.15 * n)))
    n_va = max(1, int(round(0.15 * n)))
    return np.sort(perm[n_te + n_va:]), np.sort(perm[n_te:n_te + n_va]), np.sort(perm[:n_te])


def relabel(spec: HardwareSpec, params: SystemParams, X8, applied) -> np.ndarray:
    """The expert's decision for recorded states, all at once: the measurements ``X8`` (N, 8) of
    one run from reset (its previous sample gives the io estimate) and the vector being applied
    at each sample, whoever chose it (mpc.label_features with ``applied``)."""
    return label_features(np.asarray(X8, dtype=float).T, params, spec.expert(), np.asarray(applied, dtype=np.int64))


def first_costs(spec: HardwareSpec, conds, names, X, cond_id) -> np.ndarray:
    """(N, 7): the expert's cost of each first vector (the cost of its best continuation at the
    spec's horizon) for network-input rows ``X`` with feature ``names`` (they must include if, vc,
    vref, if and vc at k-1 and the applied switch states, as FEATURE_SETS do), ``cond_id`` indexing
    ``conds`` (each row's plant). argmin over the 7 (first minimum) is the expert's label."""
    X = np.asarray(X, dtype=float)
    col = {n: X[:, i] for i, n in enumerate(names)}
    missing = [n for n in FEATURE_SETS["expert"] if n not in col]        # what the decision depends on
    if missing:
        raise ConfigError(f"the expert's costs need the input(s) {', '.join(missing)}")
    cplx = lambda a, k="": col[f"{a}_alpha{k}"] + 1j * col[f"{a}_beta{k}"]        # noqa: E731
    i_f, v_c, vref, if_p, vc_p = cplx("if"), cplx("vc"), cplx("vref"), cplx("if", "_prev"), cplx("vc", "_prev")
    S = np.stack([col[n] for n in feat.APPLIED_NAMES], axis=1).round().astype(np.int64)
    code = S @ np.array([4, 2, 1])
    by_code = np.full(8, -1, np.int64)
    by_code[feat.SWITCH_TABLE @ np.array([4, 2, 1])] = np.arange(len(feat.SWITCH_TABLE))
    applied = by_code[code]
    if (applied < 0).any():
        raise ValueError("applied switch states that are no inverter vector")
    out = np.empty((len(X), feat.SWITCH_TABLE.shape[0]))
    options = spec.expert()
    for ci in np.unique(cond_id):
        rows = np.flatnonzero(cond_id == ci)
        model = MPCModel.from_params(conds[ci].params)
        io = io_estimate(model, if_p[rows], vc_p[rows], v_c[rows])
        for b in range(0, len(rows), 4096):                 # 4096 x 343 sequences at a time
            r, sl = rows[b:b + 4096], slice(b, b + 4096)
            J = costs(model, options, i_f[r], v_c[r], io[sl], vref[r], applied[r])
            out[r] = J.reshape(len(r), out.shape[1], -1).min(axis=2)
    return out


def soft_targets(J1, train_rows) -> tuple:
    """(q (N, 7), T): softmax(-(J1 - min J1) / T), T = SOFT_T_REL x the median gap between the best
    and the second best first vector on ``train_rows``."""
    dJ = J1 - J1.min(axis=1, keepdims=True)
    gap = float(np.median(np.sort(dJ[train_rows], axis=1)[:, 1])) if len(train_rows) else 0.0
    T = SOFT_T_REL * gap if gap > 0 else 1.0          # (no training rows or no gap: any T, 1 V^2)
    q = np.exp(-dJ / T)
    return q / q.sum(axis=1, keepdims=True), T


def network_in_the_loop(model, cond: Condition):
    """The float64 network driving the condition's plant with the one-period delay:
    (X8 rows, the vector applied at each sample)."""
    from ..control.ann import ANNController
    from ..physics.simulate import run
    res = run(cond.params, cond.load, ANNController(model), cond.t_end, computation_delay=True,
              load_steps=cond.steps)
    return res.inputs, feat.applied_from_decisions(res.decisions)


# ---------------------------------------------------------------------------------- training
ROUND_CHECK_LOADS = ("R1", "open", "rect4")       # closed-loop THD reported after every round
ROUND_CHECK_T = 0.17                              # 0.07 s + 5 two-cycle windows at 50 Hz


def _check_conditions(conds) -> list:
    """(load name, condition, THD windows) of the ROUND_CHECK_LOADS at the rated reference: where
    the closed-loop THD of the network and of its expert shows what each DAgger round buys."""
    by_name = {c.name: c for c in conds}
    out = []
    for name in ROUND_CHECK_LOADS:
        c = by_name.get(f"100%-{name}")
        if c is not None:
            out.append((name, c, int((ROUND_CHECK_T - 0.07) * c.params.f / 2 + 1e-9)))
    return out


def _closed_loop_thd(c, controller, windows: int) -> float:
    """Steady-state THD of a Python controller on one condition, one-period delay."""
    from ..physics.simulate import run, thd_windows
    r = run(c.params, c.load, controller, ROUND_CHECK_T, computation_delay=True)
    return float(np.mean(thd_windows(r, windows=windows)))


def expert_dataset(spec: HardwareSpec, *, workers: int = 2, progress: bool = False):
    """The expert's closed-loop trajectories over the envelope, with every feature a hardware
    network can take (FEATURE_SETS["full"]: any feature set selects from it, so one cached dataset
    serves them all)."""
    from ..learn.dataset import build_dataset
    return build_dataset(envelope(spec), features=FEATURE_SETS["full"], options=spec.expert(), workers=workers,
                         progress=progress)


def train_hardware(spec: HardwareSpec, *, workers: int = 2, progress: bool = False, log=None, dataset=None,
                   dataset_s: float | None = None):
    """Expert data over the envelope, then ``spec.training["dagger_rounds"]`` DAgger rounds; returns
    (ANNModel with its profile, expert, plant and provenance in place, report dict). ``dataset``:
    the expert's dataset (:func:`expert_dataset`) if already built, with the time it took in
    ``dataset_s`` (the pipeline caches it)."""
    from ..control.ann import ANNController
    from ..control.mpc import FSMPC
    from ..learn.dataset import Dataset
    from ..learn.train import TrainConfig, evaluate, train, without_timings
    say = log or (lambda msg: None)
    t0 = time.perf_counter()
    conds = envelope(spec)
    if dataset is None:
        dataset = expert_dataset(spec, workers=workers, progress=progress)
        dataset_s = time.perf_counter() - t0
    expert_ds = dataset.select(spec.feature_names)
    tr_c, va_c, te_c = split_conditions(len(conds), spec.seed)
    trs = spec.training
    soft = trs["targets"] == "soft"
    cfg = TrainConfig(hidden=trs["hidden"], seed=spec.seed, max_fail=trs["max_fail"], epochs=trs["epochs"],
                      soft_alpha=SOFT_ALPHA if soft else 0.0)
    rounds = []
    X, y, cid, t = expert_ds.X, expert_ds.y, expert_ds.cond_id, expert_ds.t
    J1 = first_costs(spec, conds, spec.feature_names, X, cid) if soft else None
    origin = np.zeros(len(y), dtype=np.int16)             # 0: the expert's trajectories, r: DAgger round r
    model = None
    checks = _check_conditions(conds)
    expert_thd = {name: _closed_loop_thd(c, FSMPC(c.params, spec.expert()), w) for name, c, w in checks}
    for r in range(trs["dagger_rounds"] + 1):
        if r > 0:
            tr0 = time.perf_counter()
            Xs, ys, cs, ts = [], [], [], []
            for i, c in enumerate(conds):
                X8, applied = network_in_the_loop(model, c)
                Xs.append(feat.build(spec.feature_names, X8, applied))
                ys.append(relabel(spec, c.params, X8, applied))
                cs.append(np.full(len(X8), i, np.int32))
                ts.append(np.arange(len(X8)) * c.params.Ts)
            if soft:
                J1 = np.concatenate([J1] + [first_costs(spec, conds, spec.feature_names, Xr, cr)
                                            for Xr, cr in zip(Xs, cs)])
            X = np.concatenate([X] + Xs)
            y = np.concatenate([y] + ys)
            cid = np.concatenate([cid] + cs)
            t = np.concatenate([t] + ts)
            origin = np.concatenate([origin, np.full(sum(len(v) for v in ys), r, np.int16)])
            t_rollout = time.perf_counter() - tr0
        else:
            t_rollout = 0.0
        ds = Dataset(X, y, cid, t, conds, spec.feature_names, "annmpc-hardware",
                     {**expert_ds.options, "dagger_rounds": r})
        split = (np.flatnonzero(np.isin(cid, tr_c)), np.flatnonzero(np.isin(cid, va_c)),
                 np.flatnonzero(np.isin(cid, te_c) & (origin == 0)))      # test: the expert's own trajectories
        q, T = soft_targets(J1, split[0]) if soft else (None, None)
        say(f"train: round {r}: {len(split[0]):,} training rows ({trs['hidden']} hidden units, SCG"
            + (f", soft targets T = {T:.3g} V^2" if soft else "") + ") ...")
        res = train(ds, cfg, split=split, progress=progress, soft=q)
        model = res.model
        m = res.metrics
        info = {"round": r, "rows": int(len(y)), "train_rows": int(len(split[0])),
                "test_accuracy": m["test_accuracy"], "val_accuracy": m["val_accuracy"],
                "train_accuracy": m["train_accuracy"], "epochs_run": m["epochs_run"],
                "stop_reason": m["stop_reason"], "train_s": m["wall_s"], "rollout_s": t_rollout}
        if soft:
            info["soft_temperature"] = T
        if r > 0:
            held = np.flatnonzero(np.isin(cid, te_c) & (origin > 0))
            info["test_accuracy_visited"] = evaluate(model, X[held], y[held])["accuracy"]
        info["closed_loop"] = {name: {"thd_ann": _closed_loop_thd(c, ANNController(model), w),
                                      "thd_expert": expert_thd[name]} for name, c, w in checks}
        rounds.append(info)
        say(f"train: round {r}: test accuracy {m['test_accuracy']:.4f}"
            + (f", on the states the network visits {info['test_accuracy_visited']:.4f}" if r > 0 else ""))
    model.profile = "hardware"
    model.expert = spec.expert_dict()
    model.plant = spec.params.to_dict()
    model.computation_delay = True
    model.meta["hardware"] = without_timings({"spec": spec.to_dict(), "conditions": [c.name for c in conds],
                                              "split_conditions": {"train": [conds[i].name for i in tr_c],
                                                                   "val": [conds[i].name for i in va_c],
                                                                   "test": [conds[i].name for i in te_c]},
                                              "rounds": rounds, "expert_samples": int(expert_ds.n_samples)})
    report = {"test_accuracy": rounds[-1]["test_accuracy"], "rounds": rounds, "dataset_s": dataset_s,
              "total_s": time.perf_counter() - t0, "conditions": len(conds)}
    return model, report


def hardware_spec_from(params: SystemParams, **kw) -> HardwareSpec:
    """A spec with defaults; ``kw`` left out when None."""
    return HardwareSpec(params, **{k: v for k, v in kw.items() if v is not None})
