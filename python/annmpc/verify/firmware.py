"""A generated firmware folder as the verification sees it: the manifest, the built controllers,
the model it came from, and the Python references of each controller (:class:`Pair`).

The MPC C bakes in the plant constants: for a case whose plant differs from the firmware's, the
MPC controllers are regenerated for that plant with the firmware's options (same generator, same
templates) and built separately; rows say whether the C came from the firmware or was regenerated
(``c_source``). The ANN C does not depend on the plant and is always the firmware's.
"""
from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path

from .. import __version__
from ..control.ann import ANNModel, load_model
from ..control.mpc import MPCOptions
from ..errors import ConfigError
from ..fileio import regenerate_hint
from ..physics.conditions import Condition
from ..physics.params import SystemParams
from .cbuild import BuiltControllers, CController, build
from .references import design_controller, references_for


def _json_rt(o):
    return json.loads(json.dumps(o))


def folder_model_file(directory, manifest: dict) -> Path:
    """The network a generated folder was made from: its own copy (model.json) first, else the
    path its manifest names (folders generated before they carried their network)."""
    d = Path(directory)
    rec = manifest.get("model_file")
    if not rec:
        raise ConfigError(f"{d}/manifest.json does not name its model: pass --model model.json")
    p = Path(rec)
    for cand in (d / p, p, d.parent.parent / p):            # the folder's own copy first
        if cand.is_file():
            return cand
    raise ConfigError(f"the model {rec} named by {d}/manifest.json is missing: pass --model "
                      f"or regenerate with {regenerate_hint(d)}")


def check_model_file(path, directory, manifest: dict) -> None:
    """A one-line error unless ``path`` is the network (sha256) the folder's manifest records."""
    model = manifest.get("model") if isinstance(manifest.get("model"), dict) else {}
    want = model.get("sha256")
    if want and hashlib.sha256(Path(path).read_bytes()).hexdigest() != want:
        raise ConfigError(f"{path} is not the model {directory} was generated from (sha256 differs): restore "
                          f"it, pass the right --model, or generate a new folder (an edited folder is not replaced)")


class Firmware:
    """A generated firmware folder (manifest + built controllers) and what rebuilds its Python
    references: the model it was generated from and the generator options."""

    def __init__(self, directory, model_path=None):
        self.dir = Path(directory)
        self.built: BuiltControllers = build(self.dir)
        m = self.manifest = self.built.manifest
        try:
            self.params = SystemParams(**m["plant"])
            self.mpc_options = MPCOptions(**m["mpc_options"])
        except (KeyError, TypeError) as e:
            raise ConfigError(f"{self.dir}/manifest.json: missing or bad plant/mpc_options ({e})") from None
        self._model_path = None if model_path is None else Path(model_path)
        self._model = None
        self._mpc_cache: dict = {}

    @property
    def names(self) -> list:
        return [c["name"] for c in self.manifest["controllers"]]

    def entry(self, name: str) -> dict:
        return self.built.entry(name)

    # ---- the model
    def model_file(self) -> Path:
        if self._model_path is not None:
            if not self._model_path.is_file():
                raise ConfigError(f"model {self._model_path} not found")
            return self._model_path
        return folder_model_file(self.dir, self.manifest)

    @property
    def model(self) -> ANNModel:
        if self._model is None:
            path = self.model_file()
            check_model_file(path, self.dir, self.manifest)
            self._model = load_model(path)
        return self._model

    # ---- contexts
    @property
    def tanh(self) -> str:
        return self.manifest.get("model", {}).get("tanh", "table")

    def _ranges(self) -> tuple:
        """Fixed MPC ranges: the firmware's explicit ones, or None (= the plant's defaults)."""
        from ..codegen.mpc_gen import default_ranges
        for e in self.manifest["controllers"]:
            if e["kind"] == "fsmpc" and e["arithmetic"] == "fixed":
                c = e["context"]
                dv, di = default_ranges(self.params)
                return (None if c["v_range"] == dv else c["v_range"], None if c["i_range"] == di else c["i_range"])
        return None, None

    def _decorate(self, ctx: dict) -> dict:
        from ..codegen import firmware as fwm
        ctx["version"] = __version__
        ctx["in_type"] = "float" if ctx["arithmetic"] == "float32" else "int32_t"
        ctx["state_fields"] = fwm._state_fields(ctx)
        ctx["title"] = fwm._title(ctx)
        return ctx

    def context(self, name: str, params: SystemParams | None = None, model_L=None, model_C=None) -> dict:
        """The full (integer arrays included) context of controller ``name``; for an MPC, for
        the plant ``params`` (default: the firmware's) and the believed L/C."""
        from ..codegen import ann_gen, mpc_gen
        e = self.entry(name)
        if e["kind"] == "ann":
            if e["arithmetic"] == "float32":
                ctx = ann_gen.float_context(self.model, name, self.tanh)
            else:
                c = e["context"]
                ctx = ann_gen.fixed_context(self.model, name, int(c["width"]), float(c["margin"]),
                                            c.get("fixed_tanh", "interp"))
        else:
            p = self.params if params is None else params
            if e["arithmetic"] == "float32":
                ctx = mpc_gen.float_context(p, self.mpc_options, name, model_L=model_L, model_C=model_C)
            else:
                vr, ir = self._ranges()
                try:
                    ctx = mpc_gen.fixed_context(p, self.mpc_options, name, v_range=vr, i_range=ir,
                                                model_L=model_L, model_C=model_C)
                except ValueError as err:     # the firmware's declared ranges do not fit this plant
                    raise ConfigError(f"{name} on the plant Vdc = {p.Vdc:g} V: {err} (the firmware's --v-range "
                                      "/ --i-range)") from None
        ctx = self._decorate(ctx)
        if e["kind"] == "ann" or (params is None and model_L is None and model_C is None):
            from ..codegen.firmware import _json_safe_ctx
            if _arith(_json_rt(_json_safe_ctx(ctx))) != _arith(_json_rt(e["context"])):
                raise ConfigError(f"{name}: the context rebuilt from the model and options differs from "
                                  f"{self.dir}/manifest.json (generated by another version?): run {regenerate_hint(self.dir)}")
        return ctx

    # ---- MPC C for a given plant
    def _mpc_contexts(self, params: SystemParams, model_L=None, model_C=None) -> tuple:
        """({name: ctx} of the MPC controllers for plant ``params`` and believed L/C, whether their
        constants are the firmware's own: the same plain-data context = the same C)."""
        from ..codegen import firmware as fwm
        ctxs = {e["name"]: self.context(e["name"], params, model_L, model_C)
                for e in self.manifest["controllers"] if e["kind"] == "fsmpc"}
        same = all(_constants(_json_rt(fwm._json_safe_ctx(ctx))) == _constants(self.entry(n)["context"])
                   for n, ctx in ctxs.items())
        return ctxs, same

    def uses_firmware_c(self, params: SystemParams, model_L=None, model_C=None) -> bool:
        """Whether the MPC for this plant and believed L/C is the firmware's own C (no build)."""
        return self._mpc_contexts(params, model_L, model_C)[1]

    def mpc_build(self, params: SystemParams, model_L=None, model_C=None):
        """(BuiltControllers, {name: ctx}, source) of the MPC controllers for plant ``params`` and
        believed L/C: the firmware's own build when their contexts equal the manifest's (same
        constants: "firmware"), else the same generator's output for them, written to a cache
        folder and built separately ("regenerated")."""
        key = (tuple(sorted(params.to_dict().items())), model_L, model_C)
        if key in self._mpc_cache:
            return self._mpc_cache[key]
        from ..codegen import firmware as fwm
        from ..codegen.render import environment, render
        ctxs, same = self._mpc_contexts(params, model_L, model_C)
        if same:
            out = (self.built, ctxs, "firmware")
        else:
            env = environment()
            files, entries = {}, []
            for name, ctx in ctxs.items():
                e = dict(self.entry(name))
                files[e["header"]] = render(env, "controller.h.j2", ctx)
                files[e["sources"][0]] = render(env, fwm._template(ctx), ctx)
                e.update(title=ctx["title"], ops=ctx["ops"], context=_json_rt(fwm._json_safe_ctx(ctx)))
                entries.append(e)
            for h in self.manifest.get("support_headers", fwm.SUPPORT_HEADERS):
                files[h] = (self.dir / h).read_text(encoding="utf-8")
            man = {"schema": fwm.MANIFEST_SCHEMA, "generator": "annmpc", "generator_version": __version__,
                   "support_headers": list(self.manifest.get("support_headers", fwm.SUPPORT_HEADERS)),
                   "plant": params.to_dict(), "mpc_options": self.mpc_options.to_dict(),
                   "model_mismatch": {"L": model_L, "C": model_C}, "regenerated_from": str(self.dir),
                   "controllers": entries,
                   "files": {f: hashlib.sha256(t.encode()).hexdigest() for f, t in sorted(files.items())}}
            d = _sil_gen_dir() / hashlib.sha256(json.dumps(man, sort_keys=True).encode()).hexdigest()[:16]
            from ..fileio import atomic_dir, prune_build_dirs, touch
            if (d / "manifest.json").is_file():
                touch(d)
            else:
                prune_build_dirs(d.parent, "[0-9a-f]" * 16)
                with atomic_dir(d) as tmp:
                    for f, t in sorted(files.items()):
                        (tmp / f).write_text(t, encoding="utf-8")
                    (tmp / "manifest.json").write_text(json.dumps(man, indent=2) + "\n", encoding="utf-8")
            out = (build(d), ctxs, "regenerated")
        self._mpc_cache[key] = out
        return out


def _arith(ctx: dict) -> dict:
    """A context without what does not change the arithmetic (the op counts of the budget)."""
    return {k: v for k, v in ctx.items() if k != "ops"}


def _constants(ctx: dict) -> dict:
    """An MPC context without the plant values its C does not depend on (Vref, f, rotation enter
    only through the rotation constants, which are separate keys), nor the op counts."""
    out = _arith(ctx)
    out["params"] = {k: ctx.get("params", {}).get(k) for k in ("Ts", "L", "C", "Vdc", "R_f")}
    return out


def _sil_gen_dir() -> Path:
    root = os.environ.get("ANNMPC_SIL_DIR")
    return Path(root) if root else Path.home() / ".cache" / "annmpc" / "sil"


@dataclass
class Pair:
    """A C controller with its references (see the module docstring's table)."""
    name: str
    kind: str
    arithmetic: str
    c: CController
    reference: object
    float_reference: object | None
    exact_reference: object | None
    c_source: str


def make_pair(fw: Firmware, name: str, params: SystemParams, model_L=None, model_C=None, *,
              backend=None) -> Pair:
    """The C controller ``name`` for plant ``params`` and its references. ``backend(built, name)``
    makes the C controller (default: :class:`CController`, the host build through cffi; see
    verify.targets for the emulated Cortex-M4F and the PIL link)."""
    e = fw.entry(name)
    kind, ar = e["kind"], e["arithmetic"]
    make_c = backend or CController
    if kind == "fsmpc":
        built, ctxs, source = fw.mpc_build(params, model_L, model_C)
        ctx = ctxs[name]
    else:
        built, ctx, source = fw.built, fw.context(name), "firmware"
    ref, fref, exact = references_for(ctx, fw.model if kind == "ann" else None, params, fw.mpc_options, fw.tanh,
                                      model_L, model_C)
    return Pair(name, kind, ar, make_c(built, name), ref, fref, exact, source)


def case_params(fw: Firmware, case: Condition, kind: str) -> SystemParams:
    """The case's plant with the reference rotation the controller was built for: the model's
    training rotation for the ANN, the firmware plant's for the MPC (its constants depend on it
    with delay compensation or a horizon above 1). The rotation only changes the reference's sense."""
    rot = fw.manifest.get("model", {}).get("rotation") if kind == "ann" else fw.params.rotation
    return case.params.with_(rotation=rot) if rot else case.params


def python_reference(fw: Firmware, kind: str, params: SystemParams, model_L=None, model_C=None):
    """The Python float controller a user simulates (the THD baseline)."""
    return design_controller(kind, fw.model if kind == "ann" else None, params, fw.mpc_options, model_L, model_C)


def resolve_controllers(fw: Firmware, text: str | None) -> list:
    """Controller names from 'mpc_f32,ann_q16' (prefix optional); None = all in the manifest."""
    if not text:
        return fw.names
    out = []
    for item in (s.strip() for s in text.split(",")):
        if not item:
            continue
        hits = [n for n in fw.names if n == item or n.endswith("_" + item)]
        if len(hits) != 1:
            raise ConfigError(f"unknown controller {item!r} (have: {', '.join(fw.names)})")
        out.append(hits[0])
    if not out:
        raise ConfigError(f"no controllers named in {text!r} (have: {', '.join(fw.names)})")
    return out
