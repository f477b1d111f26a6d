"""``annmpc firmware``: the main job. Dataset and model are built on first use and cached by
content hash under ``--cache`` (default build/cache); the C is written atomically."""
from __future__ import annotations

import sys
from pathlib import Path

from ..errors import ConfigError
from .common import (DEFAULT_CACHE, DEFAULT_FIRMWARE, MPC_FLAGS, UsageError, a_or_an, add_mpc_args, add_plant_args,
                     int_in, mpc_flags_given, mpc_options_from_args, plant_from_args, print_json,
                     refuse_load_options, si_value)

PAPER_MARGIN = 2.0           # fixed-point ANN: declared input range = training range x margin
HARDWARE_MARGIN = 1.5
# The options that train a hardware network (flag, argparse dest): refused with --profile paper,
# and, with --hidden, beside --model (which brings a network as trained)
HARDWARE_TRAINING = (("--rated-R", "rated_R"), ("--dagger-rounds", "dagger_rounds"), ("--max-fail", "max_fail"),
                     ("--epochs", "epochs"), ("--targets", "targets"), ("--features", "features"))


def tanh_agreement(model, X, table: str = "table") -> float:
    """Share of decisions a table tanh leaves unchanged vs exact tanh (float64): the float C's
    ("table") or the fixed-point option's one-read table ("direct")."""
    from ..codegen import ann_gen
    from ..control.ann import decide
    return float((decide(ann_gen.float_emulate(model, X, table)) == model.predict(X)).mean())


def _hardware_spec(a, params):
    from ..learn.hardware import hardware_spec_from
    if a.measured_io:
        raise UsageError("--measured-io does not apply to --profile hardware (its expert estimates io, as the "
                         "firmware's inputs allow)")
    if a.delay_comp:
        raise UsageError("--delay-comp is implied by --profile hardware (its expert is delay-compensated)")
    return hardware_spec_from(params, horizon=a.horizon, lambda_u=a.lambda_u, rated_R=a.rated_R, hidden=a.hidden,
                              dagger_rounds=a.dagger_rounds, seed=a.seed or 0, features=a.features,
                              max_fail=a.max_fail, epochs=a.epochs, targets=a.targets)


def _rated(model, params) -> str:
    """' (rated)' after a hardware network's Vref when it is its rated one, ' (rated X V)' below it."""
    from ..fileio import is_number
    rated = (model.plant or {}).get("Vref")
    if not is_number(rated):
        return ""
    return " (rated)" if abs(params.Vref - rated) <= 1e-9 * rated else f" (rated {rated:g} V)"


def training_record(meta: dict) -> tuple:
    """(DAgger rounds of a hardware network or None, its test accuracy or None) from a model file's
    free-form metadata: whatever is not in the shape annmpc writes counts as absent."""
    def get(d, key):
        return d.get(key) if isinstance(d, dict) else None
    rounds = get(get(meta, "hardware"), "rounds")
    rounds = rounds if isinstance(rounds, list) and rounds and all(isinstance(r, dict) for r in rounds) else None
    acc = get(rounds[-1] if rounds else get(get(meta, "training"), "metrics"), "test_accuracy")
    from ..fileio import is_number
    ok = is_number(acc) and 0.0 <= acc <= 1.0
    return rounds, (float(acc) if ok else None)


def cmd_firmware(a) -> int:
    from ..codegen import porting
    from ..codegen.firmware import FirmwareOptions
    from ..codegen.mpc_gen import declared_ranges
    from ..control.ann import check_use, load_model_file
    from ..control.mpc import MPCOptions
    from ..fileio import check_generated_dir, check_out_dir
    from ..verify.golden import generate_firmware
    refuse_load_options(a, "the generated controllers do not depend on the load (a --case's load is ignored "
                           "too; the hardware profile's envelope is set by --rated-R)")
    check_generated_dir(a.out, "--out")           # never replace a folder of the user's, before any work
    check_out_dir(a.cache, "--cache")
    params, _load, _case, _t = plant_from_args(a)
    try:                              # the fixed MPC's input ranges, explicit or the plant's defaults
        declared_ranges(params, a.v_range, a.i_range)
    except ValueError as e:
        raise UsageError(f"fixed-point MPC: {e}: set --v-range / --i-range") from None
    flags = [f for f, _ in HARDWARE_TRAINING]
    if a.profile == "paper" and any(getattr(a, dest) is not None for _, dest in HARDWARE_TRAINING):
        raise UsageError(f"{', '.join(flags[:-1])} and {flags[-1]} apply to --profile hardware")
    if a.model:
        given = [f for f, dest in (("--hidden", "hidden"), ("--seed", "seed")) + HARDWARE_TRAINING
                 if getattr(a, dest) is not None]
        if given:
            raise UsageError(f"{', '.join(given)} {'shapes' if len(given) == 1 else 'shape'} the network trained "
                             f"here; with --model the network is {a.model} as trained: drop "
                             f"{'it' if len(given) == 1 else 'them'} or --model")
    spec = _hardware_spec(a, params) if a.profile == "hardware" and not a.model else None
    quiet = a.json
    X_train = None                    # the training inputs, where the tanh tables' agreement is measured
    if a.model:
        mpath = Path(a.model)
    elif spec is not None:
        from ..learn.pipeline import cached_hardware_inputs, ensure_hardware_model
        mpath, _report = ensure_hardware_model(Path(a.cache), spec, quiet=quiet)
        X_train = cached_hardware_inputs(Path(a.cache), spec)
    else:
        from ..learn.pipeline import ensure_model
        mpath, ds = ensure_model(Path(a.cache), 70, hidden=a.hidden or 15, seed=a.seed or 0, quiet=quiet)
        X_train = ds.X
    model, sha = load_model_file(mpath)
    check_use(model, params, where=str(mpath))
    from ..codegen.ann_gen import check_float32
    check_float32(model, a.tanh, where=f"model {mpath}")     # the float C's constants, before any work
    if len(model.layers) < 2:
        raise ConfigError(f"model {mpath}: the network has no hidden layer (a linear classifier): the generated "
                          "controllers need at least one")
    if a.profile == "hardware" and model.profile != "hardware":
        raise UsageError(f"{mpath} is {a_or_an(model.profile)} network, not a hardware one (drop --profile hardware)")
    mpc = mpc_options_from_args(a)
    if model.profile == "hardware":
        # the firmware's FS-MPC is the network's own expert: an MPC option that contradicts it is refused
        expert = model.expert_options() or MPCOptions(delay_comp=True)
        given = mpc_flags_given(a)
        clash = [flag for flag, field in MPC_FLAGS if flag in given and getattr(mpc, field) != getattr(expert, field)]
        if clash:
            raise UsageError(f"{', '.join(clash)}: the firmware's FS-MPC is the hardware network's own expert "
                             f"(horizon {expert.horizon}, lambda_u {expert.lambda_u:g}, measured io "
                             f"{'on' if expert.measured_io else 'off'}) from {mpath}: drop {'it' if len(clash) == 1 else 'them'} "
                             "or train a network for that expert")
        mpc = expert
    from ..codegen.ann_gen import fixed_tanh_for
    direct = [f"q{w}" for w in (16, 32) if fixed_tanh_for(a.fixed_tanh, w) == "direct"]   # q16 by default
    extra = {}
    if X_train is not None and X_train.shape[1] == model.inputs:
        extra["tanh_table_decision_agreement"] = tanh_agreement(model, X_train)
        if direct:
            extra["fixed_tanh_decision_agreement"] = tanh_agreement(model, X_train, "direct")
    if a.margin is None:
        # a hardware network's envelope is its plant's whole operating range (start-ups and load
        # steps included): 50 % headroom; measured at h3, q16 vs float 99.4 % instead of 98.9 %
        a.margin = HARDWARE_MARGIN if model.profile == "hardware" else PAPER_MARGIN
    rounds, test_acc = training_record(model.meta)      # read before the output folder is replaced
    opts = FirmwareOptions(tanh=a.tanh, fixed_tanh=a.fixed_tanh, margin=a.margin, mpc=mpc, v_range=a.v_range,
                           i_range=a.i_range)
    try:
        manifest = generate_firmware(model, params, a.out, opts, model_sha256=sha, extra=extra,
                                     steps=a.golden_steps, model_path=mpath)
    except ValueError as e:           # range analysis cannot fit a format: a user-visible limit
        raise ConfigError(f"code generation failed: {e}") from None
    words = manifest["porting_kit"]["selftest"]["c28x_words"]
    room = porting.F28335_EXAMPLE_CONST_WORDS
    if words > room:
        print(f"warning: the golden tables ({words:,} words) do not fit one flash range of the F28335 example's linker "
              f"file ({room:,}): use --golden-steps {a.golden_steps * room // words} or fewer for a self-test on that "
              f"board", file=sys.stderr)
    if a.json:
        print_json({"out": str(a.out), "model_file": str(mpath), "profile": model.profile, "network": model.shape_text,
                    "test_accuracy": test_acc, "expert": model.expert or {"kind": "fsmpc", **mpc.to_dict()},
                    "plant": params.to_dict(), "rounds": rounds, "golden_c28x_words": words,
                    "controllers": [{k: c[k] for k in ("name", "kind", "arithmetic", "ops")}
                                    for c in manifest["controllers"]],
                    "files": manifest["files"]})
        return 0
    print(f"wrote {len(manifest['files']) + 1} files to {a.out}/ (manifest.json lists them)")
    print(f"  plant: Ts = {params.Ts * 1e6:g} us, L = {params.L * 1e3:g} mH, C = {params.C * 1e6:g} uF, "
          f"Vdc = {params.Vdc:g} V, Vref = {params.Vref:g} V{_rated(model, params)}; model {mpath} "
          f"({model.shape_text}, {model.profile} profile"
          + (f", test accuracy {test_acc:.4f} against its expert" if test_acc is not None else "") + ")")
    wn = max(len(c["name"]) for c in manifest["controllers"])
    wt = max(len(c["title"]) for c in manifest["controllers"])      # the columns fit the longest title
    for c in manifest["controllers"]:
        ops = c["ops"]
        main = ", ".join(f"{k} {v}" for k, v in sorted(ops.items(), key=lambda kv: -kv[1])[:4])
        print(f"  {c['name']:<{wn}}  {c['title']:<{wt}}  {main}")
    st = manifest["porting_kit"]["selftest"]["controllers"]
    ties = sum(g["ties_left_out"] for g in st.values())
    print(f"  porting kit: annmpc_selftest.c with {sum(g['steps'] for g in st.values())} golden steps "
          f"({a.golden_steps} per controller; float32 near ties left out: {ties}), annmpc_pil_target.c, "
          f"annmpc_board.h; firmware sha256 {manifest['firmware_sha256'][:16]}...")
    print(f"  golden tables: {words:,} words of C28x flash (the F28335 example's largest const range: {room:,})")
    if "tanh_table_decision_agreement" in manifest:
        print(f"  table tanh: max error {manifest['model']['tanh_max_error']:.2e}, decisions equal to exact tanh "
              f"on {100 * manifest['tanh_table_decision_agreement']:.3f} % of the training inputs")
    if "fixed_tanh_decision_agreement" in manifest:
        print(f"  fixed-point tanh, direct table ({' and '.join(direct)}): max error {manifest['model']['fixed_tanh_max_error']:.2e}, decisions "
              f"equal to exact tanh on {100 * manifest['fixed_tanh_decision_agreement']:.3f} % of the training inputs "
              f"(float64, before rounding to Q15/Q30)")
    if model.profile == "paper":
        print(f"  note: the paper profile's network imitates the paper's FS-MPC, which assumes each decision is "
              f"applied at once; a DSP applies it one period late (the F28335 example's ISR does): for the board, "
              f"`annmpc firmware --profile hardware --horizon 1` with the same plant options (`make firmware "
              f"PROFILE=hardware HORIZON=1` for the default plant) trains a network for this plant on the "
              f"delay-compensated FS-MPC")
    if Path(a.out).resolve() == Path(DEFAULT_FIRMWARE).resolve():
        print("next: `make sil` checks the C against Python, `annmpc selftest` runs the golden vectors on host and "
              "Cortex-M4F, `make budget` estimates C28x cycles")
    else:                                   # the make targets read the default folder
        print(f"next: `annmpc sil --firmware {a.out}` checks the C against Python, `annmpc selftest --firmware "
              f"{a.out}` runs the golden vectors on host and Cortex-M4F, `annmpc budget --firmware {a.out}` "
              "estimates C28x cycles")
    return 0


def register(sub) -> None:
    p = sub.add_parser("firmware", help="generate the C controllers and manifest.json (the main job)",
                       description="Generate float32 and fixed-point C for the ANN controller and the FS-MPC loop. "
                                   "Without --model: --profile paper (default) builds annmpc's 70-condition "
                                   "dataset and trains the paper's 8-15-7 MLP; --profile hardware trains a "
                                   "network for this plant on the delay-compensated FS-MPC of --horizon 1..3 "
                                   "(the one a DSP can run: decisions applied one period late), and the MPC C is "
                                   "that expert. Datasets and models are cached by content hash.")
    p.add_argument("--profile", choices=("paper", "hardware"), default="paper",
                   help="paper (default): the paper's network across its training plants; hardware: a network "
                        "for this plant's operating envelope, one-period delay, inputs incl. the previous "
                        "sample and the vector being applied")
    p.add_argument("--model", help="use this model.json instead of the cached default")
    p.add_argument("--rated-R", dest="rated_R", type=si_value("ohm"),
                   help="hardware profile: rated resistive load [ohm] of the envelope (default 10)")
    p.add_argument("--dagger-rounds", type=int_in(0, 10),
                   help="hardware profile: DAgger rounds (the network drives, the expert relabels; default 1 "
                        "at horizon 1 and 2, 0 at 3)")
    p.add_argument("--max-fail", type=int_in(1, 1000),
                   help="hardware profile: stop training after this many validation failures in a row "
                        "(default 6, MATLAB's, at horizon 1 and 2; 200 at 3)")
    p.add_argument("--epochs", type=int_in(1, 100_000),
                   help="hardware profile: the most SCG epochs of each training (default 1000, MATLAB's, at "
                        "horizon 1 and 2; 5000 at 3)")
    p.add_argument("--targets", choices=("hard", "soft"),
                   help="hardware profile: train on the expert's decisions (hard; default at horizon 1 and 2) "
                        "or also on its preference among all 7 vectors from its costs (soft, + KL to a "
                        "softmax of the costs; default at horizon 3)")
    p.add_argument("--features", choices=("expert", "full"),
                   help="hardware profile: network inputs, expert (default: what the expert's decision depends "
                        "on, 13 inputs) or full (the 8 measurements, the previous 8, the applied vector: 19)")
    p.add_argument("--out", type=Path, default=DEFAULT_FIRMWARE,
                   help=f"output folder (default {DEFAULT_FIRMWARE}), replaced as a whole: it must be new, empty or "
                        f"one annmpc generated, with no file added or edited since")
    p.add_argument("--cache", type=Path, default=DEFAULT_CACHE, help=f"dataset/model cache (default {DEFAULT_CACHE})")
    p.add_argument("--hidden", type=int_in(1, 1024),
                   help="hidden units of the network trained here (default 15 paper; hardware 8 / 11 / 12 at "
                        "horizon 1 / 2 / 3)")
    p.add_argument("--seed", type=int_in(0, 2**63 - 1), help="training seed of the network trained here (default 0)")
    p.add_argument("--tanh", choices=("table", "libm"), default="table",
                   help="float ANN activation: table + linear interpolation (default) or libm tanhf")
    p.add_argument("--fixed-tanh", choices=("auto", "interp", "direct"), default="auto",
                   help="fixed-point ANN tanh: interp (256 lines, max error ~1e-4), direct (one read of a "
                        "1,281-entry table, no interpolation: max error ~2e-3, 7 (q16) / 10 (q32) worst-case C28x "
                        "cycles less per hidden unit) or auto (default: direct in q16, whose inputs' steps matter "
                        "more than the table's error, interp in q32)")
    p.add_argument("--margin", type=si_value(lo=0.5, hi=100.0, lo_open=False),
                   help="fixed-point ANN: declared input range = training range x margin, in [0.5, 100] (default 2; "
                        "1.5 for a hardware network, whose training covers its plant's envelope)")
    p.add_argument("--golden-steps", type=int_in(10, 4000), default=256,
                   help="self-test: golden input vectors per controller (default 256)")
    p.add_argument("--v-range", type=si_value("V", lo=0.0),
                   help="fixed-point MPC: declared |v| range [V], at least 2/3 Vdc, the longest inverter vector (default Vdc)")
    p.add_argument("--i-range", type=si_value("A", lo=0.0),
                   help="fixed-point MPC: declared |i| range [A], > 0 (default 4 Vdc sqrt(C/L))")
    add_plant_args(p, with_load=False)
    add_mpc_args(p)
    p.add_argument("--json", action="store_true", help="print a JSON summary")
    p.set_defaults(func=cmd_firmware)
