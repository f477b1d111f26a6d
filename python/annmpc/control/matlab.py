"""MATLAB-trained networks -> :class:`ANNModel` (``annmpc import``).

Two readers produce the same :class:`MatlabNet`: :mod:`annmpc.control.genfunction` (the ``.m``
file ``genFunction(net)`` writes, read as literal constants, never evaluated) and
:func:`read_mat` (a ``-v7`` ``.mat`` file of the plain variables ``tools/export_for_annmpc.m``
saves). :func:`to_model` is the one back end, so both routes give the same model.

MATLAB's formulas (samples as columns, ``IWk_1``/``LWk_j`` of shape units x inputs):

* ``removeconstantrows_apply``: ``x(keep,:)`` (1-based), kept inputs in their order;
* ``mapminmax_apply``: ``(x - xoffset) .* gain + ymin``; MATLAB builds it as ``xoffset = xmin``,
  ``gain = (ymax - ymin) ./ (xmax - xmin)`` (a constant row gets gain 1, xoffset ymin), so
  ``ymax`` is folded into ``gain``. annmpc stores ``x_min = xoffset``, ``x_max = xoffset +
  (ymax - ymin) ./ gain``, ``y_min = ymin``, ``y_max = ymax``: the same affine map (checked to
  1e-12 relative), with ``ymax`` = MATLAB's default 1 unless the ``.mat`` file states ``x1_ymax``
  (only the recorded x_max, the training range, depends on it; the function does not);
* layer k: ``a_k = f_k(b_k + W_k a_{k-1})`` with tansig ``2./(1+exp(-2n))-1`` (= tanh), logsig
  ``1./(1+exp(-n))``, purelin; the output layer may be softmax, purelin, logsig or tansig;
  annmpc keeps its pre-activation as the 7 logits (each is increasing, so the argmax, i.e. the
  decision, is the same; softmax: ``exp(n - max n) / sum``);
* output ``mapminmax_reverse`` ``(y - ymin) ./ gain + xoffset``: folded into a purelin output
  layer (``W / gain``, ``(b - ymin) / gain + xoffset``); after another output transfer it is
  accepted only when it is the same increasing map for every class (the argmax is unchanged),
  else rejected, as is output ``removeconstantrows`` (a class constant in training).
"""
from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path

import numpy as np

from .. import __version__
from ..errors import ConfigError
from ..fileio import read_input
from . import features as feat
from .ann import CLASSES, N_CLASSES, ANNModel, Layer, minmax_gain_offset

MAT_FORMAT = "annmpc-matlab-mlp/1"
HIDDEN_TRANSFERS = {"tansig": "tanh", "logsig": "logsig", "purelin": "linear"}
OUTPUT_TRANSFERS = ("softmax", "purelin", "logsig", "tansig")
INPUT_PROCESSING = ("removeconstantrows", "mapminmax")
DEFAULT_YMAX = 1.0               # MATLAB's mapminmax default range [-1, 1]
SCALING_RTOL = 1e-12             # x_min/x_max must reproduce MATLAB's gain and offset this closely
DEFAULT_ROTATION = "paper"       # a MATLAB network for this controller is trained on the paper's data


@dataclass
class MatlabNet:
    """A static feed-forward MATLAB network as read from a file (MATLAB's own orientation)."""
    layers: list                                   # [(W (S, in), b (any shape of S values), transfer)]
    inputs: list                                   # [(process fcn, settings dict)] in application order
    outputs: list = field(default_factory=list)    # [(process fcn, settings dict)] in application order
    n_raw: int | None = None                       # raw input count, when the file states it
    source: dict = field(default_factory=dict)     # format, dialect, variant, ...


def _vector(v, n: int, what: str, where: str) -> np.ndarray:
    a = np.asarray(v, dtype=float)
    if a.ndim > 2 or a.size != n or (a.ndim == 2 and 1 not in a.shape):
        raise ConfigError(f"{where}: {what} has shape {a.shape}, expected {n} values")
    a = a.reshape(-1)
    if not np.all(np.isfinite(a)):
        raise ConfigError(f"{where}: {what} holds non-finite values")
    return a


def _scalar(settings: dict, key: str, what: str, where: str) -> float:
    if key not in settings:
        raise ConfigError(f"{where}: {what} is missing")
    return float(_vector(settings[key], 1, what, where)[0])


def _layers(net: MatlabNet, where: str) -> list:
    """[(W, b, transfer)] with shapes chained and checked (MATLAB names in the messages)."""
    if not net.layers:
        raise ConfigError(f"{where}: no layers")
    out, n_in = [], None
    for k, (W, b, tf) in enumerate(net.layers, start=1):
        wname = "IW1_1" if k == 1 else f"LW{k}_{k - 1}"
        W = np.asarray(W, dtype=float)
        if W.ndim != 2 or W.size == 0:
            raise ConfigError(f"{where}: {wname} has shape {W.shape}, expected a matrix")
        if n_in is not None and W.shape[1] != n_in:
            raise ConfigError(f"{where}: {wname} has shape {W.shape}: layer {k - 1} has {n_in} units, so "
                              f"{wname} needs {n_in} columns")
        if not np.all(np.isfinite(W)):
            raise ConfigError(f"{where}: {wname} holds non-finite values")
        b = _vector(b, W.shape[0], f"b{k}", where)
        last = k == len(net.layers)
        if last and tf not in OUTPUT_TRANSFERS:
            raise ConfigError(f"{where}: output layer {k}: transfer function {tf!r} is not supported "
                              f"(supported: {', '.join(OUTPUT_TRANSFERS)})")
        if not last and tf not in HIDDEN_TRANSFERS:
            raise ConfigError(f"{where}: hidden layer {k}: transfer function {tf!r} is not supported "
                              f"(supported: {', '.join(HIDDEN_TRANSFERS)})")
        out.append((W, b, tf))
        n_in = W.shape[0]
    return out


def _input_chain(net: MatlabNet, R: int, where: str):
    """(keep as 0-based indices or None, xoffset, gain, ymin, ymax) of the input processing."""
    fcns = [f for f, _s in net.inputs]
    for f in fcns:
        if f not in INPUT_PROCESSING:
            raise ConfigError(f"{where}: input processing {f!r} is not supported "
                              f"(supported: {', '.join(INPUT_PROCESSING)})")
    if fcns not in (["mapminmax"], ["removeconstantrows", "mapminmax"]):
        raise ConfigError(f"{where}: input processing {fcns or 'none'} is not supported: annmpc needs mapminmax "
                          "(optionally after removeconstantrows), which also gives the training range")
    keep = None
    if fcns[0] == "removeconstantrows":
        k = np.asarray(net.inputs[0][1].get("keep", []), dtype=float).reshape(-1)
        if k.size == 0:
            raise ConfigError(f"{where}: removeconstantrows keeps no input")
        if not np.all(k == np.round(k)) or k.min() < 1 or len(set(k.tolist())) != k.size:
            raise ConfigError(f"{where}: removeconstantrows keep must hold distinct 1-based indices")
        if k.size != R:
            raise ConfigError(f"{where}: removeconstantrows keeps {k.size} inputs, IW1_1 has {R} columns")
        keep = k.astype(int) - 1
    s = net.inputs[-1][1]
    for key in ("xoffset", "gain"):
        if key not in s:
            raise ConfigError(f"{where}: mapminmax {key} is missing")
    xoffset = _vector(s["xoffset"], R, "mapminmax xoffset", where)
    gain = _vector(s["gain"], R, "mapminmax gain", where)
    ymin = _scalar(s, "ymin", "mapminmax ymin", where)
    ymax = _scalar(s, "ymax", "mapminmax ymax", where) if "ymax" in s else DEFAULT_YMAX
    if not ymax > ymin:
        raise ConfigError(f"{where}: mapminmax ymin = {ymin:g} needs ymax > ymin (ymax {ymax:g}"
                          f"{'' if 'ymax' in s else ', the MATLAB default: genFunction does not write it'})")
    if np.any(gain <= 0):
        raise ConfigError(f"{where}: mapminmax gain must be positive (input {int(np.argmin(gain)) + 1})")
    return keep, xoffset, gain, ymin, ymax


def _scaling(xoffset, gain, ymin, ymax, names, where: str):
    """annmpc's x_min/x_max for MATLAB's mapminmax, checked to give the same gain and offset."""
    x_min = xoffset.copy()
    x_max = xoffset + (ymax - ymin) / gain
    g, o = minmax_gain_offset(x_min, x_max, ymin, ymax)
    o_matlab = ymin - gain * xoffset
    scale = np.maximum.reduce([np.abs(o_matlab), np.abs(gain * xoffset), np.ones_like(o_matlab)])
    bad = (np.abs(g - gain) > SCALING_RTOL * gain) | (np.abs(o - o_matlab) > SCALING_RTOL * scale)
    if np.any(bad):
        i = int(np.argmax(bad))
        raise ConfigError(f"{where}: mapminmax of input {names[i]} (xoffset {xoffset[i]:.17g}, gain {gain[i]:.17g}) "
                          "cannot be written as an x_min/x_max range without losing precision")
    return x_min, x_max


def _output_steps(net: MatlabNet, W, b, tf: str, where: str):
    """Fold (purelin) or drop (a common increasing map) the output processing; returns W, b and
    the steps that were dropped (they do not change the argmax)."""
    dropped = []
    for fcn, s in net.outputs:
        if fcn != "mapminmax":
            what = "removeconstantrows (a class was constant in training)" if fcn == "removeconstantrows" else repr(fcn)
            raise ConfigError(f"{where}: output processing {what} is not supported")
        n = W.shape[0]
        gain = _vector(s.get("gain", []), n, "output mapminmax gain", where)
        xoffset = _vector(s.get("xoffset", []), n, "output mapminmax xoffset", where)
        ymin = _scalar(s, "ymin", "output mapminmax ymin", where)
        if tf == "purelin":
            W, b = W / gain[:, None], (b - ymin) / gain + xoffset
        elif np.all(gain == gain[0]) and gain[0] > 0 and np.all(xoffset == xoffset[0]):
            dropped.append({"fcn": fcn, "gain": float(gain[0]), "xoffset": float(xoffset[0]), "ymin": ymin})
        else:
            raise ConfigError(f"{where}: output mapminmax after a {tf} output layer maps the classes differently, "
                              "so it cannot be folded into the logits (export the network without output processing)")
    return W, b, dropped


def parse_names(text: str | None, what: str) -> tuple | None:
    """'a,b,c' -> ('a', 'b', 'c') (None stays None)."""
    if text is None:
        return None
    names = tuple(t.strip() for t in text.split(",") if t.strip())
    if not names:
        raise ConfigError(f"--{what} is empty")
    return names


def _class_rows(classes, where: str) -> np.ndarray:
    """Row of the MATLAB output holding each annmpc class (the permutation to apply)."""
    stated = tuple(CLASSES if classes is None else classes)
    if sorted(stated) != sorted(CLASSES) or len(stated) != N_CLASSES:
        raise ConfigError(f"{where}: --classes must list the 7 switch states {', '.join(CLASSES)} once each, "
                          f"in the network's output order; got {', '.join(stated)}")
    return np.array([stated.index(c) for c in CLASSES])


def to_model(net: MatlabNet, *, features=None, classes=None, rotation: str | None = None,
             where: str = "network", meta: dict | None = None) -> ANNModel:
    """The ANNModel computing the same decisions (and logits) as the MATLAB network.

    ``features``: names of the network's raw inputs in its own order (default annmpc's 8);
    ``classes``: switch states of its output rows in order (default annmpc's); ``rotation``:
    the reference rotation of its training data (default ``paper``)."""
    layers = _layers(net, where)
    R = layers[0][0].shape[1]
    raw = feat.PAPER_8 if features is None else features
    try:
        raw = feat.validate(raw)
    except ConfigError as e:
        raise ConfigError(f"{where}: --features: {e}") from None
    hint = "" if features is not None else " (annmpc's 8 by default: state them with --features)"
    if net.n_raw is not None and net.n_raw != len(raw):
        raise ConfigError(f"{where}: the network takes {net.n_raw} inputs, the features name {len(raw)}{hint}")
    keep, xoffset, gain, ymin, ymax = _input_chain(net, R, where)
    if keep is not None:
        if keep.max() >= len(raw):
            raise ConfigError(f"{where}: removeconstantrows keeps input {keep.max() + 1}, the features name {len(raw)}")
        remove = np.asarray(net.inputs[0][1].get("remove", np.zeros(0)), dtype=float).reshape(-1)
        if remove.size and sorted(np.concatenate((keep + 1, remove)).tolist()) != list(range(1, len(raw) + 1)):
            raise ConfigError(f"{where}: removeconstantrows keep and remove do not split the {len(raw)} inputs")
        names = tuple(raw[i] for i in keep)
    else:
        if R != len(raw):
            raise ConfigError(f"{where}: IW1_1 has {R} columns, the features name {len(raw)}{hint}")
        names = raw
    x_min, x_max = _scaling(xoffset, gain, ymin, ymax, names, where)
    W_out, b_out, tf_out = layers[-1]
    W_out, b_out, dropped = _output_steps(net, W_out, b_out, tf_out, where)
    if W_out.shape[0] != N_CLASSES:
        raise ConfigError(f"{where}: the output layer has {W_out.shape[0]} units; annmpc's network chooses one of "
                          f"{N_CLASSES} vectors")
    rows = _class_rows(classes, where)
    out = [Layer(W, b, HIDDEN_TRANSFERS[tf]) for W, b, tf in layers[:-1]]
    out.append(Layer(W_out[rows], b_out[rows], "linear"))
    info = {**net.source, "output_transfer": tf_out,
            "input_processing": [f for f, _s in net.inputs], "output_processing": [f for f, _s in net.outputs],
            "output_processing_dropped": dropped, "matlab_transfers": [tf for _W, _b, tf in layers],
            "matlab_input_order": list(raw), "matlab_class_order": list(CLASSES if classes is None else classes),
            "removed_inputs": [] if keep is None else [raw[i] for i in range(len(raw)) if i not in set(keep.tolist())],
            "mapminmax_ymax": ymax, "mapminmax_ymax_stated": "ymax" in net.inputs[-1][1]}
    meta = {"source": info, "annmpc_version": __version__, **(meta or {})}
    rot = DEFAULT_ROTATION if rotation is None else rotation
    return ANNModel(out, x_min, x_max, rotation=rot, features=names, meta=meta, profile="imported",
                    y_min=ymin, y_max=ymax).check(where)


def file_info(name: str, data: bytes, fmt: str) -> dict:
    """Where a network came from: its file's name, format, size and SHA-256 (of the bytes read)."""
    return {"format": fmt, "file": name, "sha256": hashlib.sha256(data).hexdigest(), "bytes": len(data)}


# ------------------------------------------------------------------ MATLAB's formulas (the check)
def _transfer(tf: str, n):
    if tf == "tansig":
        return 2.0 / (1.0 + np.exp(-2.0 * n)) - 1.0
    if tf == "logsig":
        return 1.0 / (1.0 + np.exp(-n))
    if tf == "softmax":
        e = np.exp(n - n.max(axis=0, keepdims=True))
        d = e.sum(axis=0, keepdims=True)
        return e / np.where(d == 0, 1.0, d)
    return n


def matlab_outputs(net: MatlabNet, X) -> np.ndarray:
    """The MATLAB network's output (samples as rows here), by MATLAB's own formulas in float64:
    what ``annmpc import`` checks the model against."""
    x = np.asarray(X, dtype=float).T
    for fcn, s in net.inputs:
        if fcn == "removeconstantrows":
            x = x[np.asarray(s["keep"], dtype=float).reshape(-1).astype(int) - 1]
        else:
            x = (x - np.reshape(s["xoffset"], (-1, 1))) * np.reshape(s["gain"], (-1, 1)) + float(np.ravel(s["ymin"])[0])
    for W, b, tf in net.layers:
        x = _transfer(tf, np.asarray(W, float) @ x + np.reshape(np.asarray(b, float), (-1, 1)))
    for _fcn, s in net.outputs:                    # mapminmax_reverse (the only one to_model accepts)
        x = (x - float(np.ravel(s["ymin"])[0])) / np.reshape(s["gain"], (-1, 1)) + np.reshape(s["xoffset"], (-1, 1))
    return x.T


def check_against_matlab(net: MatlabNet, model: ANNModel, n: int = 10_000, seed: int = 0) -> dict:
    """Decisions of the imported model vs MATLAB's formulas on ``n`` random raw inputs spread
    over the training range (x_min..x_max, twice as wide), in annmpc's class order."""
    rng = np.random.default_rng(seed)
    raw = model.meta["source"]["matlab_input_order"]
    lo = np.zeros(len(raw))
    hi = np.ones(len(raw))
    for j, name in enumerate(model.features):
        i = raw.index(name)
        c, h = (model.x_min[j] + model.x_max[j]) / 2, (model.x_max[j] - model.x_min[j])
        lo[i], hi[i] = c - h, c + h
    X = rng.uniform(lo, hi, (n, len(raw)))
    with np.errstate(over="ignore"):               # exp of a saturated unit: inf gives the right limit
        y = matlab_outputs(net, X)[:, _class_rows(model.meta["source"]["matlab_class_order"], "check")]
        z = model.logits(X[:, [raw.index(f) for f in model.features]])
        v = _transfer(model.meta["source"]["output_transfer"], z.T).T
    for s in model.meta["source"]["output_processing_dropped"]:
        v = (v - s["ymin"]) / s["gain"] + s["xoffset"]
    top = np.sort(y, axis=1)
    agree = np.argmax(v, axis=1) == np.argmax(y, axis=1)
    return {"samples": n, "decisions_equal": int(agree.sum()),
            "disagreements_near_tie": int((~agree & (top[:, -1] - top[:, -2] <= 1e-9 * np.maximum(1, top[:, -1]))).sum()),
            "max_abs_output_diff": float(np.max(np.abs(v - y)))}


# ------------------------------------------------------------------ the .mat route
_MAT_VAR = re.compile(r"(annmpc_format|num_layers|b\d+|IW\d+_\d+|LW\d+_\d+|transfer\d+|"
                      r"x1_(?:xrows|process|keep|xoffset|gain|ymin|ymax)|"
                      r"y1_(?:process|xoffset|gain|ymin|ymax|xrows|keep|remove|constants))\Z")


def _mat_char(d: dict, key: str, where: str) -> str:
    v = np.asarray(d[key])
    if v.dtype.kind != "U":
        raise ConfigError(f"{where}: {key} must be a char array (e.g. 'tansig')")
    return "".join(v.reshape(-1).tolist()).strip()


def _mat_num(d: dict, key: str, where: str) -> np.ndarray:
    v = np.asarray(d[key])
    if v.dtype.kind not in "fiu":
        raise ConfigError(f"{where}: {key} is not numeric ({'char' if v.dtype.kind == 'U' else v.dtype})")
    return v.astype(float).reshape(v.shape if v.ndim == 2 else (1, -1))


def _mat_count(d: dict, key: str, where: str, lo: int, hi: int) -> int:
    """A scalar whole number lo..hi (num_layers, x1_xrows)."""
    v = _mat_num(d, key, where)
    x = float(v.item()) if v.size == 1 else float("nan")
    if not (v.size == 1 and x.is_integer() and lo <= x <= hi):
        raise ConfigError(f"{where}: {key} must be one whole number from {lo} to {hi}, got "
                          f"{np.array2string(v.ravel()[:4], separator=', ')}{' ...' if v.size > 4 else ''}")
    return int(x)


def read_mat(path) -> MatlabNet:
    """The documented plain variables (see README, "The .mat variable set") -> MatlabNet."""
    from scipy.io import loadmat
    from scipy.io.matlab import MatlabObject
    path = Path(path)
    where = path.name
    if not path.exists():
        raise ConfigError(f"{where}: file not found")
    data = read_input(path)                     # read once: parsed and hashed
    try:
        d = loadmat(BytesIO(data))              # no squeeze: an (S, 1) weight stays a matrix
    except NotImplementedError:
        raise ConfigError(f"{where}: a -v7.3 (HDF5) .mat file; save it with save(..., '-v7') "
                          "(tools/export_for_annmpc.m does)") from None
    except Exception as e:  # noqa: BLE001 - scipy raises many types for a file that is not a .mat
        raise ConfigError(f"{where}: not a MATLAB .mat file ({type(e).__name__}: {str(e)[:80]})") from None
    d = {k: v for k, v in d.items() if not k.startswith("__")}
    for k, v in d.items():
        if isinstance(v, MatlabObject) or (isinstance(v, np.ndarray) and v.dtype.kind in "OV"):
            raise ConfigError(f"{where}: variable {k!r} is a MATLAB object, struct or cell: scipy cannot read a "
                              "network object; save the plain variables with tools/export_for_annmpc.m")
        if not _MAT_VAR.match(k):
            raise ConfigError(f"{where}: unexpected variable {k!r} (not in the documented set: IW1_1, b1, LW2_1, "
                              "b2, ..., transfer1, ..., x1_xoffset, x1_gain, x1_ymin, ...)")
    if "annmpc_format" in d and _mat_char(d, "annmpc_format", where) != MAT_FORMAT:
        raise ConfigError(f"{where}: annmpc_format is {_mat_char(d, 'annmpc_format', where)!r}, expected {MAT_FORMAT!r}")
    ks = sorted(int(k[1:]) for k in d if re.fullmatch(r"b\d+", k))
    L = _mat_count(d, "num_layers", where, 1, 64) if "num_layers" in d else (max(ks) if ks else 0)
    expected = {"IW1_1"} | {f"LW{k}_{k - 1}" for k in range(2, L + 1)}
    for k in d:
        if re.fullmatch(r"(IW|LW)\d+_\d+", k) and k not in expected:
            raise ConfigError(f"{where}: {k} is not a connection of a {L}-layer feed-forward chain "
                              "(only IW1_1 and LWk_(k-1); no delays, skips or second inputs)")
        if re.fullmatch(r"(b|transfer)\d+", k) and not 1 <= int(re.sub(r"\D", "", k)) <= L:
            raise ConfigError(f"{where}: {k} is beyond the network's {L} layers (num_layers)")
    layers = []
    for k in range(1, L + 1):
        wname = "IW1_1" if k == 1 else f"LW{k}_{k - 1}"
        for key in (wname, f"b{k}", f"transfer{k}"):
            if key not in d:
                raise ConfigError(f"{where}: layer {k}: {key} is missing")
        layers.append((_mat_num(d, wname, where), _mat_num(d, f"b{k}", where), _mat_char(d, f"transfer{k}", where)))

    def chain(io: str, known: dict) -> list:
        if f"{io}_process" in d:
            fcns = [f.strip() for f in _mat_char(d, f"{io}_process", where).split(",") if f.strip()]
        else:
            fcns = [f for f, key in known.items() if f"{io}_{key}" in d]
        steps = []
        for f in fcns:
            fields = {"removeconstantrows": ("keep", "xrows", "remove", "constants"),
                      "mapminmax": ("xoffset", "gain", "ymin", "ymax")}.get(f, ())
            steps.append((f, {fld: _mat_num(d, f"{io}_{fld}", where) for fld in fields if f"{io}_{fld}" in d}))
        return steps

    n_raw = _mat_count(d, "x1_xrows", where, 1, 1024) if "x1_xrows" in d else None
    return MatlabNet(layers, chain("x1", {"removeconstantrows": "keep", "mapminmax": "xoffset"}),
                     chain("y1", {"removeconstantrows": "keep", "mapminmax": "xoffset"}), n_raw,
                     file_info(path.name, data, "matlab-mat"))
