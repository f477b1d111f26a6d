"""The MLP controller: a versioned ``model.json`` and its float64 Python reference controller
(argmax on the logits, the first maximum wins).

A model is an input scaling (MATLAB ``mapminmax``), then dense layers ``a = act(W a_prev + b)``,
hidden activations ``tanh`` (MATLAB tansig), ``logsig`` or ``linear`` (purelin), the last layer
linear with 7 outputs (the logits; a softmax on top would not change the argmax). The paper's
network is 8-15-7 with one tanh layer; trained (annmpc train), imported (MATLAB) and hardware
networks use the same object. The inputs are named features (:mod:`annmpc.control.features`).

Schema ``annmpc.model/2`` (arrays as nested JSON lists, row-major):
  architecture: {inputs: n, layers: [H1, ..., 7], activations: ["tanh", ..., "linear"]}
  features:     input names in order (see control.features)
  classes:      switch states "100" ... "111" (class index = position)
  scaling:      {method: "mapminmax", x_min: [n], x_max: [n], y_min: -1, y_max: 1}
  weights:      {layers: [{W: [out][in], b: [out]}, ...]}   (layer 1 acts on *scaled* inputs)
  rotation:     reference rotation of the data it was trained on ("positive" | "paper")
  profile:      "paper" | "hardware" | "imported" (what the network is for; README "Two profiles")
  expert:       the FS-MPC options that labelled its data (or null)
  plant:        the SystemParams it was trained for (hardware profile; null for the paper's
                network, which spans several plants)
  computation_delay: whether its decisions are applied one period late
  training, dataset, seed, annmpc_version, source: provenance (free-form)
``annmpc.model/1`` files (one tanh layer, keys W1/b1/W2/b2, 8 or 16 inputs) are still read.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import ConfigError
from ..fileio import is_number
from ..physics.params import RANGES as PARAM_RANGES
from ..physics.params import ROTATIONS
from ..physics.vectors import SWITCH_STATES
from . import features as feat

SCHEMA = "annmpc.model/2"
SCHEMA_V1 = "annmpc.model/1"
CLASSES = tuple("".join(map(str, s)) for s in SWITCH_STATES)
N_CLASSES = len(CLASSES)
ACTIVATIONS = ("tanh", "logsig", "linear")
PROFILES = ("paper", "hardware", "imported")
_OWN_KEYS = ("schema", "architecture", "features", "classes", "scaling", "weights", "rotation", "profile",
             "expert", "plant", "computation_delay")


def feature_names(delay: bool) -> tuple:
    """The paper's 8 inputs, or 16 with the previous sample (``--delay-features``)."""
    return feat.WITH_PREV_16 if delay else feat.PAPER_8


def with_previous(X) -> np.ndarray:
    """(N, F) rows of one run -> (N, 2F): each row, then the row before it (zeros at k = 0)."""
    X = np.asarray(X)
    return np.concatenate((X, feat.previous_rows(X)), axis=1)


def minmax_gain_offset(x_min, x_max, y_min=-1.0, y_max=1.0):
    """mapminmax as an affine map y = gain * x + offset; a constant feature maps to y_min."""
    x_min, x_max = np.asarray(x_min, float), np.asarray(x_max, float)
    span = x_max - x_min
    gain = np.where(span > 0, (y_max - y_min) / np.where(span > 0, span, 1.0), 1.0)
    offset = y_min - gain * x_min
    return gain, offset


def activate(act: str, z):
    if act == "tanh":
        return np.tanh(z)
    if act == "logsig":
        return 1.0 / (1.0 + np.exp(-z))
    return z


@dataclass
class Layer:
    W: np.ndarray            # (out, in)
    b: np.ndarray            # (out,)
    activation: str = "tanh"

    def __post_init__(self) -> None:
        self.W = np.asarray(self.W, dtype=float)
        self.b = np.asarray(self.b, dtype=float)
        if self.activation not in ACTIVATIONS:
            raise ConfigError(f"unknown activation {self.activation!r} (supported: {', '.join(ACTIVATIONS)})")


@dataclass
class ANNModel:
    layers: list
    x_min: np.ndarray
    x_max: np.ndarray
    rotation: str = "paper"
    features: tuple = feat.PAPER_8
    meta: dict = field(default_factory=dict)    # training metrics, dataset hash, seed, version, source
    profile: str = "paper"
    expert: dict | None = None
    plant: dict | None = None
    computation_delay: bool = False
    y_min: float = -1.0
    y_max: float = 1.0

    @classmethod
    def mlp(cls, W1, b1, W2, b2, x_min, x_max, **kw) -> "ANNModel":
        """The paper's shape: one tanh hidden layer, linear logits."""
        return cls([Layer(W1, b1, "tanh"), Layer(W2, b2, "linear")], np.asarray(x_min, float),
                   np.asarray(x_max, float), **kw)

    # ---- shape
    @property
    def inputs(self) -> int:
        return self.layers[0].W.shape[1]

    @property
    def hidden_sizes(self) -> tuple:
        return tuple(int(layer.W.shape[0]) for layer in self.layers[:-1])

    @property
    def hidden(self) -> int:
        """Units of the first hidden layer (0 for a network without one)."""
        return self.hidden_sizes[0] if len(self.layers) > 1 else 0

    @property
    def shape_text(self) -> str:
        return "-".join(str(n) for n in (self.inputs, *self.hidden_sizes, N_CLASSES))

    @property
    def needs_prev(self) -> bool:
        return feat.needs_prev(self.features)

    @property
    def needs_applied(self) -> bool:
        return feat.needs_applied(self.features)

    # the paper's single-hidden-layer names (a convenience for callers of that shape, e.g. the tests)
    def _single(self):
        if len(self.layers) != 2:
            raise AttributeError("W1/b1/W2/b2 exist for one-hidden-layer networks only")
        return self.layers

    W1 = property(lambda self: self._single()[0].W)
    b1 = property(lambda self: self._single()[0].b)
    W2 = property(lambda self: self._single()[1].W)
    b2 = property(lambda self: self._single()[1].b)

    # ---- function
    def scale(self, X):
        g, o = minmax_gain_offset(self.x_min, self.x_max, self.y_min, self.y_max)
        return np.asarray(X, float) * g + o

    def logits(self, X):
        """Logits for network inputs X of shape (..., inputs), float64."""
        a = self.scale(X)
        for layer in self.layers:
            a = activate(layer.activation, a @ layer.W.T + layer.b)
        return a

    def predict(self, X):
        return decide(self.logits(X))

    def check(self, where: str = "model") -> "ANNModel":
        """Shapes chain, 7 linear outputs, finite numbers, known features: one-line errors."""
        if not self.layers:
            raise ConfigError(f"{where}: no layers")
        try:
            feats = feat.validate(self.features)
        except ConfigError as e:
            raise ConfigError(f"{where}: {e}") from None
        n = len(feats)
        for name, v in (("x_min", self.x_min), ("x_max", self.x_max)):
            if np.shape(v) != (n,):
                raise ConfigError(f"{where}: scaling {name} has shape {np.shape(v)}, expected ({n},) for {n} features")
            if not np.all(np.isfinite(v)):
                raise ConfigError(f"{where}: scaling {name} holds non-finite values")
        if np.any(self.x_max < self.x_min):
            raise ConfigError(f"{where}: scaling has x_max < x_min")
        with np.errstate(over="ignore"):
            span_ok = np.all(np.isfinite(self.x_max - self.x_min))
        if not span_ok:
            raise ConfigError(f"{where}: scaling x_max - x_min overflows (values near the float64 limit)")
        if not (np.isfinite(self.y_min) and np.isfinite(self.y_max) and self.y_max > self.y_min):
            raise ConfigError(f"{where}: scaling needs finite y_min < y_max")
        for k, layer in enumerate(self.layers, start=1):
            if layer.W.ndim != 2 or layer.W.shape[1] != n:
                raise ConfigError(f"{where}: layer {k} weights have shape {layer.W.shape}, expected (*, {n})")
            if layer.b.shape != (layer.W.shape[0],):
                raise ConfigError(f"{where}: layer {k} bias has shape {layer.b.shape}, expected ({layer.W.shape[0]},)")
            if not (np.all(np.isfinite(layer.W)) and np.all(np.isfinite(layer.b))):
                raise ConfigError(f"{where}: layer {k} holds non-finite values")
            if not 1 <= layer.W.shape[0] <= 1024:
                raise ConfigError(f"{where}: layer {k} has {layer.W.shape[0]} units (1..1024 supported)")
            n = layer.W.shape[0]
        if n != N_CLASSES or self.layers[-1].activation != "linear":
            raise ConfigError(f"{where}: the output layer must be linear with {N_CLASSES} units (one per vector), "
                              f"got {n} ({self.layers[-1].activation})")
        if len(self.layers) > 9:
            raise ConfigError(f"{where}: {len(self.layers) - 1} hidden layers (at most 8 supported)")
        if self.rotation not in ROTATIONS:
            raise ConfigError(f"{where}: rotation {self.rotation!r} is not one of {ROTATIONS}")
        if self.profile not in PROFILES:
            raise ConfigError(f"{where}: profile {self.profile!r} is not one of {', '.join(PROFILES)}")
        if self.profile == "hardware" and not (self.plant and self.computation_delay
                                               and (self.expert or {}).get("delay_comp", True)):
            raise ConfigError(f"{where}: a hardware network declares its plant and is trained for decisions applied "
                              "one period late (computation_delay true, its expert delay-compensated)")
        self.features = feats
        return self

    # ---- model.json
    def to_json(self) -> dict:
        return {
            "schema": SCHEMA,
            "architecture": {"inputs": self.inputs, "layers": [int(layer.W.shape[0]) for layer in self.layers],
                             "activations": [layer.activation for layer in self.layers]},
            "features": list(self.features),
            "classes": list(CLASSES),
            "scaling": {"method": "mapminmax", "x_min": np.asarray(self.x_min).tolist(),
                        "x_max": np.asarray(self.x_max).tolist(), "y_min": float(self.y_min),
                        "y_max": float(self.y_max)},
            "weights": {"layers": [{"W": layer.W.tolist(), "b": layer.b.tolist()} for layer in self.layers]},
            "rotation": self.rotation, "profile": self.profile, "expert": self.expert, "plant": self.plant,
            "computation_delay": bool(self.computation_delay),
            **self.meta,
        }

    def expert_options(self):
        """The FS-MPC options of the expert the network imitates (control.mpc.MPCOptions), or None:
        a recorded expert, delay-compensated unless it says otherwise (as a hardware network is)."""
        if not self.expert:
            return None
        from .mpc import MPCOptions
        return MPCOptions.from_dict({"delay_comp": True, **self.expert})

    # the parts of model.json that compute the network: a non-finite number there is refused
    NETWORK_KEYS = ("scaling", "weights", "plant")

    def save(self, path) -> None:
        """Write model.json as standard JSON. A NaN or an infinity in the network itself (weights,
        scaling, declared plant) is refused: no controller could run it. In the free-form
        metadata (training diagnostics such as SCG's final lambda, which may overflow) one is
        written as null, as every annmpc JSON writes it (fileio.jsonable)."""
        from ..fileio import jsonable, write_json
        d = self.to_json()
        bad = _non_finite_at({k: d[k] for k in self.NETWORK_KEYS})
        if bad is not None:
            raise ConfigError(f"{path}: not written: the network holds a non-finite number at {bad[0]} ({bad[1]})")
        write_json(path, jsonable(d))


def _non_finite_at(obj, where: str = ""):
    """(dotted path, value) of the first NaN or infinity in nested dicts/lists/tuples of ``obj``, or None."""
    if isinstance(obj, dict):
        items = ((f"{where}.{k}" if where else str(k), v) for k, v in obj.items())
    elif isinstance(obj, (list, tuple)):
        items = ((f"{where}[{i}]", v) for i, v in enumerate(obj))
    elif isinstance(obj, (float, np.floating)) and not math.isfinite(obj):
        return where, float(obj)
    else:
        return None
    for k, v in items:
        bad = _non_finite_at(v, k)
        if bad is not None:
            return bad
    return None


def _array(d: dict, key: str, where: str, shape: tuple | None = None) -> np.ndarray:
    if not isinstance(d, dict) or key not in d:
        raise ConfigError(f"{where}: missing {key!r}")
    try:
        a = np.asarray(d[key])
        if a.dtype.kind not in "fiu":       # strings ("1.0"), booleans, ragged lists: not weights
            raise ValueError
        a = a.astype(float)
    except (TypeError, ValueError):
        raise ConfigError(f"{where}: {key} is not a numeric array") from None
    if shape is not None and a.shape != shape:
        raise ConfigError(f"{where}: {key} has shape {a.shape}, expected {shape}")
    if not np.all(np.isfinite(a)):
        raise ConfigError(f"{where}: {key} holds non-finite values")
    return a


def model_from_json(d, where: str = "model") -> ANNModel:
    if not isinstance(d, dict):
        raise ConfigError(f"{where}: not a JSON object")
    schema = d.get("schema")
    if schema not in (SCHEMA, SCHEMA_V1):
        raise ConfigError(f"{where}: schema {schema!r} is not {SCHEMA!r}")
    for key in ("architecture", "scaling", "weights"):
        if not isinstance(d.get(key), dict):
            raise ConfigError(f"{where}: {key!r} must be an object")
    arch, sc, w = d["architecture"], d["scaling"], d["weights"]
    if sc.get("method") != "mapminmax":
        raise ConfigError(f"{where}: unsupported scaling {sc.get('method')!r}")
    if list(d.get("classes", [])) != list(CLASSES):
        raise ConfigError(f"{where}: class order {d.get('classes')} is not {list(CLASSES)}")
    if schema == SCHEMA_V1:
        try:
            n_in, n_h = int(arch["inputs"]), int(arch["hidden"])
        except (KeyError, TypeError, ValueError) as e:
            raise ConfigError(f"{where}: missing or bad architecture field {e}") from None
        if arch.get("activation") != "tanh" or int(arch.get("outputs", 0)) != N_CLASSES:
            raise ConfigError(f"{where}: unsupported architecture {arch}")
        layers = [Layer(_array(w, "W1", where, (n_h, n_in)), _array(w, "b1", where, (n_h,)), "tanh"),
                  Layer(_array(w, "W2", where, (N_CLASSES, n_h)), _array(w, "b2", where, (N_CLASSES,)), "linear")]
    else:
        sizes, acts, raw = arch.get("layers"), arch.get("activations"), w.get("layers")
        if not (isinstance(sizes, list) and isinstance(acts, list) and isinstance(raw, list)
                and len(sizes) == len(acts) == len(raw) and sizes):
            raise ConfigError(f"{where}: architecture.layers, architecture.activations and weights.layers must be "
                              "lists of the same length")
        layers = []
        for k, (n_out, act, lw) in enumerate(zip(sizes, acts, raw), start=1):
            lw_where = f"{where}: layer {k}"
            if act not in ACTIVATIONS:
                raise ConfigError(f"{lw_where}: unknown activation {act!r} (supported: {', '.join(ACTIVATIONS)})")
            W = _array(lw, "W", lw_where)
            b = _array(lw, "b", lw_where)
            if W.ndim != 2 or W.shape[0] != n_out:
                raise ConfigError(f"{lw_where}: W has shape {W.shape}, expected ({n_out}, *)")
            layers.append(Layer(W, b, act))
    raw_feats = d.get("features", [])
    if not (isinstance(raw_feats, list) and all(isinstance(f, str) for f in raw_feats)):
        raise ConfigError(f"{where}: features must be a list of input names, got {raw_feats!r}")
    feats = tuple(raw_feats)
    n_in = arch.get("inputs")
    if not isinstance(n_in, int) or n_in != len(feats) or n_in != layers[0].W.shape[1]:
        raise ConfigError(f"{where}: architecture.inputs {n_in!r} must equal the number of features ({len(feats)}) "
                          f"and the first layer's columns ({layers[0].W.shape[1]})")
    x_min = _array(sc, "x_min", where)
    x_max = _array(sc, "x_max", where)
    y = {}
    for key, default in (("y_min", -1.0), ("y_max", 1.0)):
        v = sc.get(key, default)
        if not (is_number(v) and abs(v) <= Y_LIMIT):
            raise ConfigError(f"{where}: scaling {key} must be a number within +-{Y_LIMIT:g}, got {v!r}")
        y[key] = float(v)
    delay = d.get("computation_delay", False)
    if not isinstance(delay, bool):
        raise ConfigError(f"{where}: computation_delay must be true or false, got {delay!r}")
    meta = {k: v for k, v in d.items() if k not in _OWN_KEYS}
    m = ANNModel(layers, x_min, x_max, d.get("rotation"), feats, meta,
                 profile=d.get("profile", "paper"), expert=_expert(d.get("expert"), where),
                 plant=_plant(d.get("plant"), where), computation_delay=delay, **y)
    return m.check(where)


Y_LIMIT = 1e6                       # |y_min|, |y_max| of mapminmax (MATLAB's default: -1, 1)


def _expert(e, where: str):
    """A model file's expert: None or the options of the FS-MPC it imitates."""
    if e is None:
        return None
    from .mpc import MPCOptions
    if not isinstance(e, dict):
        raise ConfigError(f"{where}: expert must be an object of FS-MPC options, got {e!r}")
    try:                            # a bad option is a one-line error here, not where it is used
        MPCOptions.from_dict(e)
    except ConfigError as err:
        raise ConfigError(f"{where}: expert: {err}") from None
    return e


def _plant(p, where: str):
    """A model file's declared plant: None or Ts, L, C, Vdc, f (and Vref, its rated reference) > 0."""
    if p is None:
        return None
    if not isinstance(p, dict):
        raise ConfigError(f"{where}: plant must be an object (Ts, L, C, Vdc, f), got {p!r}")
    for key in [k for k, _u in PLANT_KEYS] + (["Vref"] if "Vref" in p else []):
        v = p.get(key)
        if not (is_number(v) and math.isfinite(v) and v > 0):
            raise ConfigError(f"{where}: plant {key} must be a positive number, got {v!r}")
    return p


def load_model_file(path) -> tuple:
    """(model, sha256 of the file's bytes): the file read once, for what records its hash."""
    import hashlib

    from ..fileio import read_input
    path = Path(path)
    data = read_input(path, "model")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise ConfigError(f"{path} is not a model.json (not UTF-8 text)") from None
    try:
        d = json.loads(text)
    except json.JSONDecodeError as e:
        raise ConfigError(f"{path} is not valid JSON (line {e.lineno}: {e.msg})") from None
    return model_from_json(d, where=str(path)), hashlib.sha256(data).hexdigest()


def load_model(path) -> ANNModel:
    return load_model_file(path)[0]


def decide(z) -> np.ndarray:
    """The decision from logits (..., 7) as the generated C takes it: the first maximum wins and a
    NaN logit never replaces the best so far (so a NaN in logit 0 gives 0). Equal to np.argmax
    for finite logits."""
    z = np.asarray(z, dtype=float)
    top = z[..., 0]
    best = np.zeros(z.shape[:-1], dtype=np.int64)
    for k in range(1, z.shape[-1]):
        better = z[..., k] > top
        best = np.where(better, k, best)
        top = np.where(better, z[..., k], top)
    return best


class ANNController:
    """Float64 reference controller: ``step(x8)`` -> argmax of the logits (first maximum wins).
    The features that need memory (previous sample, vector being applied) come from its state;
    :meth:`sync` tells it the vector that was really applied when that differs from its own
    decision (a SIL run driven by another controller)."""

    kind = "ann"

    def __init__(self, model: ANNModel):
        self.model = model
        self.name = "ann"
        self.state = feat.FeatureState(model.features)
        self.reset()

    def reset(self) -> None:
        self.state.reset()
        self.last_logits = None

    def step(self, x) -> int:
        inp = self.state.inputs(x)
        z = self._logits(inp)
        self.last_logits = z
        u = int(decide(z))
        self.state.advance(x, u)
        return u

    def sync(self, u: int) -> None:
        self.state.applied = int(u)

    def _logits(self, inp):
        """The network's function; subclasses substitute an approximation (e.g. table tanh)."""
        return self.model.logits(inp)

    def batch(self, X, applied=None) -> np.ndarray:
        """Logits of a whole recorded run (rows = consecutive samples from reset), as step() would
        give them one by one; ``applied`` is the vector applied at each sample (needed when the
        model's inputs include it). A subclass that changes _logits overrides this too."""
        return self.model.logits(feat.build(self.model.features, np.asarray(X, float), applied))


# ------------------------------------------------------------------ using a model where it belongs
# (key, unit) of the plant fields a declared plant is compared on; the units are SystemParams' own
PLANT_KEYS = tuple((k, PARAM_RANGES[k][3]) for k in ("Ts", "L", "C", "Vdc", "f"))
# compared too when the plant declares them (R_f, the filter's series resistance, may be 0)
OPTIONAL_PLANT_KEYS = (("R_f", PARAM_RANGES["R_f"][3]),)
PLANT_UNITS = dict(PLANT_KEYS + OPTIONAL_PLANT_KEYS)


def plant_mismatch(declared: dict, actual) -> str | None:
    """The first PLANT_KEYS entry (then OPTIONAL_PLANT_KEYS' the plant declares) on which
    ``actual`` (a dict, or SystemParams) differs from the plant a network declares (relative 1e-9;
    absolute 1e-12 where the declared value is 0), or None. A key ``actual`` lacks counts as equal."""
    get = actual.get if isinstance(actual, dict) else (lambda k, d: getattr(actual, k, d))
    keys = [k for k, _u in PLANT_KEYS] + [k for k, _u in OPTIONAL_PLANT_KEYS if is_number(declared.get(k))]
    for key in keys:
        want, got = float(declared[key]), float(get(key, declared[key]))
        if abs(want - got) > (1e-9 * abs(want) if want != 0 else 1e-12):
            return key
    return None


def check_use(model: ANNModel, params=None, *, computation_delay: bool | None = None,
              delay_flag: str = "--computation-delay", where: str = "") -> None:
    """Refuse to run a network where it was not trained for (one-line ConfigError): a network that
    declares its plant (the hardware profile) on another plant or above its rated reference, and
    one trained for decisions applied one period late without that delay (or the reverse). The
    paper's network, trained across plants without a declared plant, runs anywhere."""
    from ..physics.units import fmt_si
    what = f"{where}: " if where else ""
    if params is not None and model.plant:
        key = plant_mismatch(model.plant, params)
        if key is not None:
            unit = PLANT_UNITS[key]
            raise ConfigError(f"{what}the network was trained for {key} = {fmt_si(float(model.plant[key]), unit)}, "
                              f"not {fmt_si(float(getattr(params, key)), unit)} (a {model.profile} network runs on "
                              f"its own plant: regenerate it for this one)")
        rated = float(model.plant.get("Vref", params.Vref))
        if params.Vref > rated * (1 + 1e-9):
            raise ConfigError(f"{what}Vref = {params.Vref:g} V is above the rated {rated:g} V the network was "
                              "trained up to")
    if computation_delay is not None and bool(computation_delay) != bool(model.computation_delay):
        if model.computation_delay:
            raise ConfigError(f"{what}the network was trained for a DSP that applies each decision one period late: "
                              f"add {delay_flag}")
        if model.profile != "paper":
            raise ConfigError(f"{what}the network was trained for decisions applied at once: drop {delay_flag}")
