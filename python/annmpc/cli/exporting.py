"""``annmpc export --onnx``: model.json -> an ONNX graph of the same function (scaling included),
checked with onnx's reference evaluator, written atomically. Needs ``pip install 'annmpc[onnx]'``."""
from __future__ import annotations

from pathlib import Path

from .common import UsageError, add_firmware_arg, comma_list, firmware_model, print_json


def cmd_export(a) -> int:
    from ..codegen import onnx_export as ox
    from ..control.ann import load_model_file
    from ..fileio import check_out_file, write_bytes
    if bool(a.model) == bool(a.firmware):
        raise UsageError("export takes the network from --model model.json or --firmware DIR (a folder annmpc "
                         "firmware wrote): " + ("not both" if a.model else "give one"))
    flag, mpath = ("--model", Path(a.model)) if a.model else ("--firmware", firmware_model(a.firmware)[0])
    check_out_file(a.onnx, "--onnx", suffix=".onnx", inputs=[(flag, mpath)])
    outputs = ox.resolve_outputs(comma_list(a.outputs))
    if mpath.is_dir():
        fw = " (a firmware folder: --firmware DIR)" if (mpath / "manifest.json").is_file() else ""
        raise UsageError(f"--model {mpath} is a directory: it takes a model.json file{fw}")
    if not mpath.is_file():
        raise UsageError(f"model {mpath} not found")
    ox.require_onnx()                              # the missing-package error before any work
    model, sha = load_model_file(mpath)
    proto = ox.build(model, dtype=a.dtype, outputs=outputs, model_sha256=sha)
    check = ox.reference_check(proto, model)
    tol = 1e-4 if a.dtype == "float32" else 1e-10
    if not check["logits_finite"]:
        raise UsageError(f"model {mpath}: every weight fits {a.dtype}, but the graph's sums overflow it on inputs "
                         f"in the training range (logits reach inf): not written"
                         + ("; export with --dtype float64" if a.dtype == "float32" else ""))
    if check["max_rel_logit_diff"] > tol:
        raise UsageError(f"the ONNX graph's logits differ from the model's by {check['max_rel_logit_diff']:.1e} "
                         f"relative (> {tol:g}): not written (a bug: please report)")
    data = proto.SerializeToString()
    write_bytes(a.onnx, data)
    report = {"out": str(a.onnx), "bytes": len(data), "opset": ox.OPSET, "ir_version": ox.IR_VERSION,
              "dtype": a.dtype, "outputs": list(outputs), "features": list(model.features), "check": check}
    if a.json:
        print_json(report)
        return 0
    print(f"wrote {a.onnx} ({len(data):,} bytes): {model.shape_text} {a.dtype}, opset {ox.OPSET}, IR {ox.IR_VERSION}, "
          f"outputs {', '.join(outputs)}")
    print(f"  input x [batch, {model.inputs}]: {', '.join(model.features)}")
    print(f"  {ox.state_rule(model)}")
    print(f"  onnx.reference check: decisions equal on {check['decisions_equal']}/{check['samples']} random inputs, "
          f"max relative logit difference {check['max_rel_logit_diff']:.1e}")
    return 0


def register(sub) -> None:
    p = sub.add_parser("export", help="export model.json as an ONNX graph (for other toolchains)",
                       description="Write the model as an ONNX graph (opset 17, IR 8) built with onnx.helper: "
                                   "the mapminmax scaling (Mul, Add), one Gemm per layer with Tanh/Sigmoid, the 7 "
                                   "logits, optionally softmax probabilities and the argmax decision. Features and "
                                   "classes are recorded in metadata_props. Needs the onnx package "
                                   "(pip install 'annmpc[onnx]').")
    p.add_argument("--onnx", type=Path, required=True, metavar="FILE.onnx", help="the ONNX file to write")
    p.add_argument("--model", metavar="model.json", help="the model to export (or --firmware)")
    add_firmware_arg(p, "a folder annmpc firmware wrote: export the network it carries (DIR/model.json, checked "
                        "against its manifest)", default=None)
    p.add_argument("--dtype", choices=("float32", "float64"), default="float32",
                   help="tensor type of the graph (default float32; float64 to check the float64 reference)")
    p.add_argument("--outputs", default="logits,decision",
                   help="comma-separated graph outputs among logits (always: added when not listed), probabilities, "
                        "decision (default logits,decision)")
    p.add_argument("--json", action="store_true", help="print a JSON summary")
    p.set_defaults(func=cmd_export)
