"""What every command shares: the one-line-error parser, SI-prefixed number arguments, JSON
output, and the plant / load / FS-MPC options (parsed into SystemParams, a load spec and
MPCOptions). Imports nothing heavy: building the parser must stay cheap."""
from __future__ import annotations

import argparse
import json
import math
import re
import sys
from pathlib import Path

from ..codegen.pil_protocol import PIL_BAUD, PIL_TIMEOUT_S
from ..errors import ConfigError
from ..fileio import DEFAULT_FIRMWARE, jsonable
from ..physics.loads import RECT_LS_DEFAULT, RECT_RS_DEFAULT, RL, OpenCircuit, Rectifier, Resistive
from ..physics.params import RANGES as PARAM_RANGES
from ..physics.params import SystemParams
from ..physics.units import parse_si

DEFAULT_CACHE = Path("build") / "cache"                   # datasets and models, by content key


class UsageError(ConfigError):
    pass


class Parser(argparse.ArgumentParser):
    """argparse with a one-line error (the usage block is one --help away). A token that starts
    like a negative number ('-25u', '-1e-3', '-3mH') is a value, not an option, so that the option
    it follows reports its range; a subcommand's parser reports its own unknown options."""

    def __init__(self, *args, **kw):
        super().__init__(*args, **kw)
        # argparse's own pattern takes only '-3' and '-.5' as values (no option here looks like a number)
        self._negative_number_matcher = re.compile(r"^-(?:\d|\.\d|inf|nan)", re.IGNORECASE)

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")

    def add_subparsers(self, **kw):
        kw.setdefault("parser_class", CommandParser)
        return super().add_subparsers(**kw)


class CommandParser(Parser):
    """A subcommand's parser. argparse leaves a subcommand's unknown options to the top-level
    parser, whose error names ``annmpc`` and its help: this one names the subcommand."""

    def parse_known_args(self, args=None, namespace=None):
        args = sys.argv[1:] if args is None else list(args)
        unknown = self._unknown_options(args)   # before argparse's "required" check, which hides them
        if unknown:
            self.error(f"unrecognized arguments: {' '.join(unknown)}")
        empty = self._empty_value(args)        # '--save ""' would read as "not given", '--out ""' as '.'
        if empty:
            self.error(f"argument {empty}: an empty value")
        ns, extras = super().parse_known_args(args, namespace)
        if extras:
            self.error(f"unrecognized arguments: {' '.join(extras)}")
        return ns, extras

    def _empty_value(self, args) -> str | None:
        """The first option given an empty value ('--out ""' or '--out='), as typed, or None."""
        known = self._option_string_actions
        for i, tok in enumerate(args):
            if tok == "--":
                break
            name, eq, value = tok.partition("=")
            act = known.get(name) if tok.startswith("-") else None
            if act is None or act.nargs == 0:
                continue
            if (eq and value == "") or (not eq and i + 1 < len(args) and args[i + 1] == ""):
                return name
        return None

    def _unknown_options(self, args) -> list:
        """The option-like tokens no option of this parser takes (argparse's rules: an exact name,
        a unique-prefix abbreviation of a long one, a short one with its value attached)."""
        known = self._option_string_actions
        longs = [o for o in known if o.startswith("--")]
        out = []
        for tok in args:
            if tok == "--":
                break
            if not tok.startswith("-") or tok == "-" or self._negative_number_matcher.match(tok):
                continue
            name = tok.split("=", 1)[0]
            if name in known or (name[:2] in known and not name.startswith("--")):
                continue
            if name.startswith("--") and self.allow_abbrev and sum(o.startswith(name) for o in longs) == 1:
                continue
            out.append(tok)
        return out


def si_value(unit: str = "", lo: float | None = None, hi: float = math.inf, *, lo_open: bool = True):
    """An argparse type: a number with an optional SI prefix and optionally ``unit`` ('25u',
    '25us'; units.parse_si), and with ``lo``: finite and in (lo, hi] ([lo, hi] if not lo_open),
    checked while parsing (before any work starts)."""
    def parse(text):
        try:
            v = parse_si(text, unit)
        except ConfigError as e:
            raise argparse.ArgumentTypeError(str(e)) from None
        if lo is not None and not (math.isfinite(v) and (lo < v if lo_open else lo <= v) and v <= hi):
            if math.isfinite(hi):
                accepted = f"in {'(' if lo_open else '['}{lo:g}, {hi:g}]"
            else:
                accepted = f"finite and {'>' if lo_open else '>='} {lo:g}"
            raise argparse.ArgumentTypeError(f"must be {accepted}{' ' + unit if unit else ''}, got {text!r}")
        return v
    parse.__name__ = f"number{' [' + unit + ']' if unit else ''}"
    return parse


def _field(name: str, ranges: dict = PARAM_RANGES):
    """si_value for a field of SystemParams (or of the load class whose RANGES are given): the
    unit its range table gives."""
    return si_value(ranges[name][3])


def int_in(lo: int, hi: int):
    """An argparse type: an integer in lo..hi, checked while parsing (before any work starts)."""
    def parse(text):
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"must be an integer in {lo}..{hi}, got {v}")
        return v
    parse.__name__ = f"integer {lo}..{hi}"
    return parse


def comma_list(text) -> list:
    """'a, b,,c' -> ['a', 'b', 'c']: the items of a comma-separated option, blanks dropped."""
    return [x.strip() for x in str(text).split(",") if x.strip()]


def a_or_an(word: str) -> str:
    """'an open', 'a resistive': the word with its indefinite article."""
    return f"{'an' if word[:1].lower() in 'aeiou' else 'a'} {word}"


def print_json(obj) -> None:
    print(json.dumps(jsonable(obj), indent=2))


# The options that choose the load: (flag, attribute).
LOAD_OPTIONS = (("--load", "load"), ("--R", "R"), ("--L-load", "L_load"), ("--R-nl", "R_nl"), ("--C-nl", "C_nl"),
                ("--R-s", "R_s"), ("--L-s", "L_s"))


def load_options_given(a) -> list:
    """The load options (LOAD_OPTIONS' flags) given on the command line."""
    return [f for f, dest in LOAD_OPTIONS if getattr(a, dest, None) is not None]


def refuse_load_options(a, why: str) -> None:
    """A one-line error when a command that does not use the load was given a load option."""
    given = load_options_given(a)
    if given:
        raise UsageError(f"{', '.join(given)}: {why}")


def add_plant_args(p: argparse.ArgumentParser, *, with_case: bool = True, with_load: bool = True) -> None:
    """The plant options; ``with_load=False``: the load options are still parsed (so that
    :func:`refuse_load_options` can say why they do not apply) but not offered in --help."""
    g = p.add_argument_group("operating point (SI units; SI prefixes and the unit accepted: 25u, 25us, 2.5m, 3k)")
    hide = (lambda text: text) if with_load else (lambda text: argparse.SUPPRESS)
    if with_case:
        from ..verify.cases import CASE_NAMES
        g.add_argument("--case", help=f"start from a named case: {CASE_NAMES}; explicit options below "
                                      "override its values")
    g.add_argument("--Ts", type=_field("Ts"), help="sampling period [s] (default 30u)")
    g.add_argument("--L", type=_field("L"), help="filter inductance [H] (default 2m)")
    g.add_argument("--C", type=_field("C"), help="filter capacitance [F] (default 40u)")
    g.add_argument("--Vdc", type=_field("Vdc"), help="DC-link voltage [V] (default 500)")
    g.add_argument("--vref", type=_field("Vref"), help="reference amplitude, phase peak [V] (default 200)")
    g.add_argument("--f", type=_field("f"), help="reference frequency [Hz] (default 50)")
    g.add_argument("--R-f", dest="R_f", type=_field("R_f"), help="filter inductor resistance [ohm] (default 0)")
    g.add_argument("--rotation", choices=("positive", "paper"),
                   help="reference rotation: positive sequence (default) or the paper data's "
                        "(vref_alpha = Vref sin wt, vref_beta = Vref cos wt)")
    g.add_argument("--load", choices=("resistive", "open", "rl", "rectifier"),
                   help=hide("load type (default resistive, or the case's)"))
    g.add_argument("--R", type=_field("R", Resistive.RANGES),
                   help=hide("load resistance [ohm] (resistive, rl; default 10)"))
    g.add_argument("--L-load", dest="L_load", type=_field("L_load", RL.RANGES), help=hide("load inductance [H] (rl)"))
    g.add_argument("--R-nl", dest="R_nl", type=_field("R_nl", Rectifier.RANGES),
                   help=hide("rectifier DC-side resistance [ohm]"))
    g.add_argument("--C-nl", dest="C_nl", type=_field("C_nl", Rectifier.RANGES),
                   help=hide("rectifier DC-side capacitance [F]"))
    g.add_argument("--R-s", dest="R_s", type=_field("R_s", Rectifier.RANGES),
                   help=hide(f"rectifier AC-side series resistance [ohm] (default {RECT_RS_DEFAULT:g})"))
    g.add_argument("--L-s", dest="L_s", type=_field("L_s", Rectifier.RANGES),
                   help=hide(f"rectifier AC-side series inductance [H] (default {RECT_LS_DEFAULT:g})"))


def get_case(name: str):
    """The Condition a --case names (S1..S50, T1..T70, RL); a one-line error listing them."""
    from ..verify.cases import get_case as resolve
    try:
        return resolve(name)
    except ConfigError as e:
        raise UsageError(f"--case: {e}") from None


def plant_overrides(a) -> dict:
    """The SystemParams fields given explicitly on the command line (--Ts ... --rotation)."""
    return {k: v for k, v in (("Ts", a.Ts), ("L", a.L), ("C", a.C), ("Vdc", a.Vdc), ("Vref", a.vref),
                              ("f", a.f), ("R_f", a.R_f), ("rotation", a.rotation)) if v is not None}


def plant_from_args(a, *, default_rotation: str | None = None, defaults: dict | None = None):
    """(SystemParams, load, case name or None, the case's t_end or None) from parsed arguments.
    ``defaults``: SystemParams fields to start from instead of SystemParams()'s own when no
    --case is given (a network's declared plant); explicit options override either."""
    load = None
    case = None
    t_end = None
    if getattr(a, "case", None):
        c = get_case(a.case)
        base, load, case, t_end = c.params.to_dict(), c.load, c.name, c.t_end
    else:
        base = {**SystemParams().to_dict(), **(defaults or {})}     # checked once, with the options below
    over = plant_overrides(a)
    if "rotation" not in over and default_rotation:
        over["rotation"] = default_rotation
    elif default_rotation and over["rotation"] != default_rotation:
        print(f"warning: --rotation {over['rotation']} overrides the rotation the network was trained on "
              f"({default_rotation}): its inputs see a reference turning the other way", file=sys.stderr)
    params = SystemParams(**{**base, **over})
    kind = a.load or (load.kind if load is not None else "resistive")
    if kind == "resistive":
        R = a.R if a.R is not None else (load.R if isinstance(load, (Resistive, RL)) else 10.0)
        load = Resistive(R)
    elif kind == "open":
        load = OpenCircuit()
    elif kind == "rl":
        if a.L_load is None and not isinstance(load, RL):
            raise UsageError("--load rl needs --L-load (and --R, default 10 ohm)")
        R = a.R if a.R is not None else (load.R if isinstance(load, (Resistive, RL)) else 10.0)
        load = RL(R, a.L_load if a.L_load is not None else load.L_load)
    else:
        prev = load if isinstance(load, Rectifier) else None
        if prev is None and (a.R_nl is None or a.C_nl is None):
            raise UsageError("--load rectifier needs --R-nl and --C-nl")
        load = Rectifier(a.R_nl if a.R_nl is not None else prev.R_nl,
                         a.C_nl if a.C_nl is not None else prev.C_nl,
                         a.R_s if a.R_s is not None else (prev.R_s if prev else RECT_RS_DEFAULT),
                         a.L_s if a.L_s is not None else (prev.L_s if prev else RECT_LS_DEFAULT))
    for flag, val, kinds in (("--R-nl", a.R_nl, ("rectifier",)), ("--C-nl", a.C_nl, ("rectifier",)),
                             ("--R-s", a.R_s, ("rectifier",)), ("--L-s", a.L_s, ("rectifier",)),
                             ("--L-load", a.L_load, ("rl",)), ("--R", a.R, ("resistive", "rl"))):
        if val is not None and load.kind not in kinds:
            raise UsageError(f"{flag} does not apply to {a_or_an(load.kind)} load")
    return params, load, case, t_end


def add_firmware_arg(p, what: str = "generated firmware folder", **kw) -> None:
    """``--firmware DIR`` (default DEFAULT_FIRMWARE; ``default=None``: no default, --help says none),
    for the commands that read a generated folder."""
    default = kw.pop("default", str(DEFAULT_FIRMWARE))
    p.add_argument("--firmware", default=default, metavar="DIR",
                   help=what if default is None else f"{what} (default {DEFAULT_FIRMWARE})", **kw)


def firmware_model(folder, flag: str = "--firmware") -> tuple:
    """(the network a generated firmware folder carries, its manifest): the model file as `sil`
    finds it (verify.firmware.folder_model_file: its model.json first), checked against the sha256
    the manifest records; only manifest.json and the network are checked (a folder whose C was
    edited for a port still gives its network)."""
    from ..verify.cbuild import read_manifest
    from ..verify.firmware import check_model_file, folder_model_file
    d = Path(folder)
    try:
        m = read_manifest(d, check_files=False)
        path = folder_model_file(d, m)
        check_model_file(path, d, m)
    except ConfigError as e:
        raise UsageError(f"{flag}: {e}") from None
    return path, m


def add_mpc_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("FS-MPC options (all off by default = the paper's expert)")
    g.add_argument("--delay-comp", action="store_true",
                   help="delay compensation: predict k+1 with the vector being applied, choose the sequence from k+1 "
                        "against vref(k+2), vref(k+3), ... (pair with --computation-delay)")
    g.add_argument("--horizon", type=int_in(1, 3), default=1,
                   help="prediction horizon 1, 2 or 3: every one of the 7^N vector sequences is costed, the first "
                        "vector of the best is applied (default 1)")
    g.add_argument("--lambda-u", dest="lambda_u", type=si_value("V^2"), default=0.0, metavar="V2",
                   help="switching effort [V^2]: add lambda_u x (inverter legs that switch) for every transition of "
                        "the sequence, the first from the vector chosen last step (default 0)")
    g.add_argument("--measured-io", action="store_true", help="use the measured load current instead of the estimate")


# the FS-MPC options: (flag, MPCOptions field); an option left at MPCOptions' default was not given
MPC_FLAGS = (("--delay-comp", "delay_comp"), ("--horizon", "horizon"), ("--measured-io", "measured_io"),
             ("--lambda-u", "lambda_u"))


def mpc_flags_given(a) -> list:
    """The FS-MPC flags given on the command line (a value other than MPCOptions()'s), read from
    the parsed values as they are: an out-of-range one counts as given, not as an error."""
    from ..control.mpc import MPCOptions
    unset = MPCOptions()
    return [flag for flag, field in MPC_FLAGS if getattr(a, field) != getattr(unset, field)]


def mpc_options_from_args(a):
    from ..control.mpc import MPCOptions
    return MPCOptions(delay_comp=a.delay_comp, horizon=a.horizon, measured_io=a.measured_io,
                      lambda_u=a.lambda_u)


def add_pil_link_args(g) -> None:
    """Serial-link options of a PIL target (``annmpc sil --pil``, ``annmpc selftest --targets pil``)."""
    g.add_argument("--baud", type=int_in(300, 12_000_000), help=f"PIL baud rate (default {PIL_BAUD})")
    g.add_argument("--pil-timeout", type=si_value("s"), metavar="S",
                   help=f"PIL: seconds to wait for each reply (default {PIL_TIMEOUT_S:g})")


def check_pil_link_args(a) -> None:
    """The serial-link options: refused without a PIL port (``a.pil`` of sil, ``a.port`` of
    selftest), else their defaults filled in and the timeout's range checked."""
    import math
    port = getattr(a, "pil", None) or getattr(a, "port", None)
    given = [f for f, v in (("--baud", a.baud), ("--pil-timeout", a.pil_timeout)) if v is not None]
    if given and not port:
        raise UsageError(f"{', '.join(given)} appl{'ies' if len(given) == 1 else 'y'} to a PIL link only "
                         f"(sil --pil PORT, selftest --targets pil --port PORT)")
    a.baud = PIL_BAUD if a.baud is None else a.baud
    a.pil_timeout = PIL_TIMEOUT_S if a.pil_timeout is None else a.pil_timeout
    if not (math.isfinite(a.pil_timeout) and 0.01 <= a.pil_timeout <= 60):
        raise UsageError(f"--pil-timeout must be in [0.01, 60] s, got {a.pil_timeout:g}")
