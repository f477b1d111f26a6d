"""Read the ``.m`` file MATLAB's ``genFunction(net)`` writes, as literal constants only: the file is
never evaluated. -> :class:`annmpc.control.matlab.MatlabNet`.

What it understands (both dialects, both variants):

* the constants section (``% ===== NEURAL NETWORK CONSTANTS =====`` up to ``% ===== SIMULATION``):
  one ``name = literal;`` per line, however long; literals are numbers (``-1``, ``0.5``,
  ``1.2e-05``, ``Inf``/``NaN`` read and then refused), ``[a b;c d]`` matrices (spaces or commas
  between columns, ``;`` between rows), ``[]`` and ``zeros(r,c)``. Every other line there is an
  error, so anything that is not a literal is refused, not run;
* names: ``b<k>``, ``IW<k>_1``, ``LW<k>_<j>`` and the processing settings, struct fields
  (modern: ``x1_step1.xoffset``) or flat (legacy, up to about R2016b: ``x1_step1_xoffset``);
* the simulation section, read by pattern, for the wiring: the ``*_apply(…, x1_stepN…)`` input
  chain and the ``*_reverse(…, y1_stepN…)`` output chain in code order, and one line per layer,
  ``ak = f_apply(repmat(bk,1,Q) + W*src);`` (no wrapper = purelin); a layer must read the layer
  before it (layer 1 the processed input) through ``IW1_1`` / ``LWk_(k-1)``;
* the cell variant ``[Y,Xf,Af] = f(X,~,~)`` and the matrix-only ``[y1] = f(x1)``; a function
  taking delay states (``Xi``, ``Ai``: a dynamic network) or a second input/output is refused.
CRLF line endings are accepted. The raw input count is read from the header comment
(``Each X{1,ts} = 8xQ matrix`` / ``x = Qx8 matrix, input #1``) when present.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ..errors import ConfigError
from ..fileio import read_input
from .matlab import MatlabNet, file_info

CONSTANTS_MARK = "% ===== NEURAL NETWORK CONSTANTS ====="
SIMULATION_MARK = "% ===== SIMULATION"
MODULES_MARK = "% ===== MODULE FUNCTIONS"

_NUM = re.compile(r"[-+]?(?:(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?|Inf|NaN)\Z")
_ASSIGN = re.compile(r"([A-Za-z]\w*(?:\.\w+)?)\s*=\s*(.*?)\s*;\s*\Z")
_LEGACY = re.compile(r"([xy]\d+_step\d+)_(\w+)\Z")
_SETTING = re.compile(r"([xy])(\d+)_step(\d+)\.(\w+)\Z")
_NETVAR = re.compile(r"b\d+|IW\d+_\d+|LW\d+_\d+\Z")
_VAR = r"(?:\w+\{1,ts\}|\w+)"
_IN_CALL = re.compile(rf"^\s*({_VAR})\s*=\s*(\w+)_apply\(\s*({_VAR})\s*,\s*x(\d+)_step(\d+)(?!\d)", re.M)
_OUT_CALL = re.compile(rf"^\s*({_VAR})\s*=\s*(\w+)_reverse\(\s*({_VAR})\s*,\s*y(\d+)_step(\d+)(?!\d)", re.M)
_LAYER_LINE = re.compile(r"^\s*a(\d+)\s*=\s*(.*?)\s*;\s*$", re.M)
_LAYER_RHS = re.compile(rf"(?:(\w+)_apply\()?\s*repmat\(\s*b(\d+)\s*,\s*1\s*,\s*Q\s*\)\s*\+\s*"
                        rf"(IW|LW)(\d+)_(\d+)\s*\*\s*({_VAR})\s*(\)?)\Z")
_SIGNATURE = re.compile(r"^\s*function\s+(?:\[[^\]]*\]|\w+)\s*=\s*(\w+)\s*\(([^)]*)\)", re.M)
_HEADER_N = re.compile(r"^\s*%.*?=\s*(?:(\d+)xQ|Qx(\d+))\s+matrix,\s+input #1", re.M)
_HEADER_INPUTS = re.compile(r"^\s*%.*?cell,\s*(\d+)\s+inputs?\b", re.M)


def literal(text: str, name: str, where: str) -> np.ndarray:
    """A MATLAB numeric literal -> 2-D float64 array (a scalar is 1 x 1). Never evaluates."""
    t = text.strip()
    m = re.fullmatch(r"zeros\(\s*(\d+)\s*,\s*(\d+)\s*\)", t)
    if m:
        return np.zeros((int(m.group(1)), int(m.group(2))))
    if _NUM.match(t):
        return np.array([[float(t)]])
    if not (t.startswith("[") and t.endswith("]")):
        raise ConfigError(f"{where}: {name} = {t[:40]!r} is not a numeric literal")
    body = t[1:-1].strip()
    if not body:
        return np.zeros((0, 0))
    rows = body.split(";")
    if rows[-1].strip() == "":
        rows = rows[:-1]
    out = []
    for r in rows:
        toks = [x for x in re.split(r"[\s,]+", r.strip()) if x]
        for tok in toks:
            if not _NUM.match(tok):
                raise ConfigError(f"{where}: {name} holds {tok[:30]!r}, not a number (only literal constants are read)")
        out.append([float(x) for x in toks])
    if not out or len({len(r) for r in out}) != 1 or not out[0]:
        raise ConfigError(f"{where}: {name} is a ragged matrix (rows of {sorted({len(r) for r in out})} values)")
    return np.array(out, dtype=float)


def _sections(text: str, where: str):
    if CONSTANTS_MARK not in text:
        raise ConfigError(f"{where}: not a genFunction file (no '{CONSTANTS_MARK}' section)")
    head, rest = text.split(CONSTANTS_MARK, 1)
    if SIMULATION_MARK not in rest:
        raise ConfigError(f"{where}: no '{SIMULATION_MARK}' section after the constants")
    consts, sim = rest.split(SIMULATION_MARK, 1)
    sim = sim.split(MODULES_MARK, 1)[0]
    first_line = head.count("\n") + 1         # the marker's line: the constants text starts on it
    return head, consts, sim, first_line


def _constants(consts: str, first_line: int, where: str):
    values, settings = {}, {}
    for n, line in enumerate(consts.split("\n"), start=first_line):
        s = line.strip()
        if not s or s.startswith("%"):
            continue
        m = _ASSIGN.match(s)
        if not m:
            raise ConfigError(f"{where}: line {n}: not a constant assignment ({s[:50]!r})")
        name, lit = m.groups()
        lm = _LEGACY.match(name)
        if lm:
            name = f"{lm.group(1)}.{lm.group(2)}"
        lw = f"{where}: line {n}"
        sm = _SETTING.match(name)
        if sm:
            io, idx, step, fld = sm.groups()
            if idx != "1":
                raise ConfigError(f"{lw}: {name}: a network with more than one "
                                  f"{'input' if io == 'x' else 'output'} is not supported")
            d = settings.setdefault((io, int(step)), {})
            if fld in d:
                raise ConfigError(f"{lw}: {name} is assigned twice")
            d[fld] = literal(lit, name, lw)
        elif _NETVAR.fullmatch(name):
            if name in values:
                raise ConfigError(f"{lw}: {name} is assigned twice")
            values[name] = literal(lit, name, lw)
        else:
            raise ConfigError(f"{lw}: unexpected constant {name!r} (a genFunction file holds b<k>, IW<k>_1, "
                              "LW<k>_<j> and x1_step*/y1_step* settings)")
    return values, settings


def _steps(calls, settings: dict, io: str, start, where: str) -> tuple:
    """[(fcn, settings)] of one processing chain in code order; each call must read the previous
    one's result (the first: ``start``). Returns (steps, last variable)."""
    steps, var, used = [], None, set()
    for dst, fcn, src, idx, step in calls:
        if idx != "1":
            raise ConfigError(f"{where}: {io}{idx}: a network with more than one "
                              f"{'input' if io == 'x' else 'output'} is not supported")
        key = (io, int(step))
        if key not in settings:
            raise ConfigError(f"{where}: {fcn} uses {io}1_step{step}, which has no settings in the constants")
        if (var is None and start is not None and not start(src)) or (var is not None and src != var):
            raise ConfigError(f"{where}: {fcn}_{'apply' if io == 'x' else 'reverse'} reads {src}, not the previous "
                              "processing step's result")
        steps.append((fcn, settings.get(key, {})))
        used.add(key)
        var = dst
    unused = sorted(k for k in settings if k[0] == io and k not in used)
    if unused:
        raise ConfigError(f"{where}: {io}1_step{unused[0][1]} settings are never applied")
    return steps, var


def _layers(sim: str, values: dict, processed: str | None, where: str) -> list:
    found = {}
    for k, rhs in _LAYER_LINE.findall(sim):
        k = int(k)
        n_w = len(re.findall(r"\b(?:IW|LW)\d+_\d+", rhs))
        if n_w > 1:
            raise ConfigError(f"{where}: layer {k} adds {n_w} weighted inputs (a recurrent or skip connection): "
                              "only feed-forward chains are supported")
        m = _LAYER_RHS.match(rhs)
        if not m or bool(m.group(1)) != bool(m.group(7)):
            raise ConfigError(f"{where}: cannot read layer {k} ('a{k} = {rhs[:50]}'): expected "
                              f"a{k} = <transfer>_apply(repmat(b{k},1,Q) + W*input)")
        tf, bk, kind, i, j, src = m.group(1), int(m.group(2)), m.group(3), int(m.group(4)), int(m.group(5)), m.group(6)
        if k in found:
            raise ConfigError(f"{where}: layer {k} is computed twice")
        want_w = "IW1_1" if k == 1 else f"LW{k}_{k - 1}"
        if bk != k or f"{kind}{i}_{j}" != want_w:
            raise ConfigError(f"{where}: layer {k} uses b{bk} and {kind}{i}_{j}; a feed-forward layer {k} uses "
                              f"b{k} and {want_w}")
        want_src = processed if k == 1 else f"a{k - 1}"
        if src != want_src:
            raise ConfigError(f"{where}: layer {k} reads {src}, expected {want_src}")
        for name in (f"b{k}", want_w):
            if name not in values:
                raise ConfigError(f"{where}: layer {k}: constant {name} is missing")
        found[k] = (values[want_w], values[f"b{k}"], tf or "purelin")
    if not found:
        raise ConfigError(f"{where}: no layer lines (a1 = ...) in the simulation section")
    L = max(found)
    missing = [k for k in range(1, L + 1) if k not in found]
    if missing:
        raise ConfigError(f"{where}: layer {missing[0]} is missing (the simulation computes a{L})")
    used = {f"b{k}" for k in found} | {"IW1_1"} | {f"LW{k}_{k - 1}" for k in found if k > 1}
    extra = sorted(set(values) - used)
    if extra:
        raise ConfigError(f"{where}: constant {extra[0]} is not used by any layer (a layer is missing?)")
    return [found[k] for k in range(1, L + 1)]


def parse(text: str, where: str = "genFunction file") -> MatlabNet:
    """The network in a genFunction file's text."""
    text = text.replace("\r\n", "\n").replace("\r", "\n")
    head, consts, sim, first = _sections(text, where)
    sig = _SIGNATURE.search(head)
    if not sig:
        raise ConfigError(f"{where}: no function line before the constants")
    args = [a.strip() for a in sig.group(2).split(",")]
    if len(args) > 1 and any(a != "~" for a in args[1:]):
        if args[0] == "X":
            raise ConfigError(f"{where}: a dynamic network (the function takes delay states {', '.join(args[1:])}): "
                              "only static feed-forward networks are supported")
        raise ConfigError(f"{where}: a network with {len(args)} inputs is not supported")
    if re.search(r"\b(Xi|Ai)\b", sim) or re.search(r"^\s*Xf\s*=\s*+(?!cell\(\s*1\s*,\s*0\s*\))", sim, re.M):
        raise ConfigError(f"{where}: a dynamic network (input/layer delay states): only static feed-forward "
                          "networks are supported")
    hi = _HEADER_INPUTS.search(head)
    if hi and int(hi.group(1)) != 1:
        raise ConfigError(f"{where}: a network with {hi.group(1)} inputs is not supported")
    hn = _HEADER_N.search(head)
    n_raw = int(hn.group(1) or hn.group(2)) if hn else None
    values, settings = _constants(consts, first, where)
    is_input = lambda v: v in ("X{1,ts}", args[0])      # noqa: E731
    inputs, processed = _steps(_IN_CALL.findall(sim), settings, "x", is_input, where)
    processed = processed or ("X{1,ts}" if args[0] == "X" else args[0])   # no processing: to_model refuses it
    layers = _layers(sim, values, processed, where)
    L = len(layers)
    outputs, out_var = _steps(_OUT_CALL.findall(sim), settings, "y", lambda v: v == f"a{L}", where)
    final = out_var or f"a{L}"
    if not re.search(rf"^\s*(?:Y\{{1,ts\}}|y1)\s*=\s*{re.escape(final)}\s*;", sim, re.M) and out_var is None:
        raise ConfigError(f"{where}: the output is not the last layer's a{L}")
    dialect = "legacy" if re.search(r"\b[xy]\d+_step\d+_\w+\s*=", consts) else "modern"
    variant = "cell" if args[0] == "X" else "matrix-only"
    return MatlabNet(layers, inputs, outputs, n_raw,
                     {"format": "matlab-genfunction", "function": sig.group(1), "dialect": dialect, "variant": variant})


def read_genfunction(path) -> MatlabNet:
    path = Path(path)
    data = read_input(path)
    net = parse(data.decode("latin-1"), path.name)
    net.source = {**file_info(path.name, data, "matlab-genfunction"),
                  **{k: v for k, v in net.source.items() if k != "format"}}
    return net
