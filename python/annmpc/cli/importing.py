"""``annmpc import``: a MATLAB-trained network (genFunction ``.m`` or the exporter's ``.mat``)
-> model.json (profile "imported"), checked against MATLAB's own formulas, written atomically."""
from __future__ import annotations

from pathlib import Path

from .common import UsageError, print_json


def cmd_import(a) -> int:
    from ..control import matlab
    from ..control.genfunction import read_genfunction
    from ..fileio import check_out_file
    check_out_file(a.out, "--out", suffix=".json", inputs=[("--matlab", a.matlab), ("--mat", a.mat)])
    src = Path(a.matlab or a.mat)
    if src.is_dir():
        raise UsageError(f"{src} is a directory: --{'matlab' if a.matlab else 'mat'} takes a "
                         f"{'genFunction .m' if a.matlab else '.mat'} file")
    if not src.is_file():
        raise UsageError(f"{src}: file not found")
    net = read_genfunction(src) if a.matlab else matlab.read_mat(src)
    model = matlab.to_model(net, features=matlab.parse_names(a.features, "features"),
                            classes=matlab.parse_names(a.classes, "classes"), rotation=a.rotation, where=src.name)
    check = matlab.check_against_matlab(net, model)
    if check["decisions_equal"] + check["disagreements_near_tie"] < check["samples"]:
        raise UsageError(f"{src.name}: the imported model disagrees with MATLAB's formulas on "
                         f"{check['samples'] - check['decisions_equal']} of {check['samples']} inputs (a bug: please report)")
    model.meta["source"]["check"] = check
    model.meta["source"]["rotation_rule"] = ("stated with --rotation" if a.rotation else
                                             "the default for an imported network: the paper's published training data")
    model.save(a.out)
    s = model.meta["source"]
    report = {"out": str(a.out), "shape": model.shape_text, "source": s, "features": list(model.features),
              "rotation": model.rotation, "profile": model.profile}
    if a.json:
        print_json(report)
        return 0
    how = (f"genFunction, {s['dialect']} dialect, {s['variant']}" if s["format"] == "matlab-genfunction"
           else "annmpc .mat variable set")
    print(f"imported {model.shape_text} ({', '.join(s['matlab_transfers'])}) from {src.name} ({how}) -> {a.out}")
    print(f"  input processing: {', '.join(s['input_processing'])}"
          + (f" (removed inputs: {', '.join(s['removed_inputs'])})" if s["removed_inputs"] else "")
          + f"; output processing: {', '.join(s['output_processing']) or 'none'}")
    print(f"  features: {', '.join(model.features)}")
    print(f"  classes (MATLAB output order): {', '.join(s['matlab_class_order'])}; rotation {model.rotation} "
          f"({s['rotation_rule']})")
    print(f"  check against MATLAB's formulas: decisions equal on {check['decisions_equal']}/{check['samples']} "
          f"random inputs over the training range, max |output difference| {check['max_abs_output_diff']:.1e}")
    print(f"next: annmpc firmware --model {a.out}")
    return 0


def register(sub) -> None:
    p = sub.add_parser("import", help="import a MATLAB-trained MLP (genFunction .m or .mat) as model.json",
                       description="Read a network trained in MATLAB: the .m file genFunction(net) writes (its "
                                   "literal constants only; the file is never run) or a .mat file of the plain "
                                   "variables tools/export_for_annmpc.m saves. Static feed-forward networks with "
                                   "mapminmax input processing (after removeconstantrows or not), any number of "
                                   "tansig/logsig/purelin hidden layers and a 7-unit softmax/purelin/logsig/tansig "
                                   "output. Writes model.json (profile 'imported') atomically.")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--matlab", metavar="FILE.m", help="a genFunction file (either dialect, cell or matrix-only)")
    g.add_argument("--mat", metavar="FILE.mat", help="a -v7 .mat file of the documented variable set")
    p.add_argument("--out", type=Path, required=True, metavar="model.json", help="the model to write")
    p.add_argument("--features", metavar="NAMES",
                   help="comma-separated names of the network's raw inputs in its order (default annmpc's: "
                        "if_alpha,if_beta,vc_alpha,vc_beta,io_alpha,io_beta,vref_alpha,vref_beta; also <name>_prev, "
                        "sa_applied, sb_applied, sc_applied)")
    p.add_argument("--classes", metavar="STATES",
                   help="comma-separated switch states of the network's 7 output rows in its order (default "
                        "annmpc's: 100,110,010,011,001,101,111); the model is stored in annmpc's order")
    p.add_argument("--rotation", choices=("paper", "positive"),
                   help="reference rotation of the training data (default paper: the published dataset's)")
    p.add_argument("--json", action="store_true", help="print a JSON summary")
    p.set_defaults(func=cmd_import)
