"""The porting kit's C, rendered from plain data: the self-test (``annmpc_selftest.c/.h``) with its
golden vectors (``annmpc_golden.h``), the PIL target (``annmpc_pil_target.c/.h``), the board
header of the F28335 example (``annmpc_board.h``) and the cycle hook (``annmpc_cycles.h``, copied).

The golden vectors themselves are computed by the verification (verify.golden: closed-loop runs
and the Python references); this module only turns them into C literals. Protocol constants of
the PIL link live here once; verify.pil reads them from here.
"""
from __future__ import annotations

import numpy as np

from .pil_protocol import (PIL_HELLO, PIL_MAX_IN, PIL_NAK, PIL_REPLY, PIL_RESET, PIL_SELFTEST, PIL_SOF,
                           PIL_STEP, PIL_TARGET_NAME_LEN, PIL_VERSION)
from .qformat import c_float, c_int, float32_fits
from .render import environment, firmware_dir, render

PORTING_HEADERS = ("annmpc_cycles.h",)
PORTING_FILES = ("annmpc_golden.h", "annmpc_selftest.h", "annmpc_selftest.c", "annmpc_pil_target.h",
                 "annmpc_pil_target.c", "annmpc_board.h") + PORTING_HEADERS

# The F28335 example's largest flash range for const data (F28335_annmpc.cmd, FLASHFGH: sectors
# H, G and F, 3 x 32K words). annmpc_selftest.c's golden tables are one input section unless the
# compiler splits them (--gen_data_subsections), and the linker splits an output section only
# between input sections: they must fit one range.
F28335_EXAMPLE_CONST_WORDS = 0x18000
RESULT_FIELDS = ("steps", "mismatches", "first_mismatch", "cycles_min", "cycles_max", "cycles_total", "unit")
CYCLE_UNITS = {0: "none", 1: "cycles", 2: "ns", 3: "ticks"}


def crc16(data: bytes, crc: int = 0xFFFF) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection), as annmpc_pil_target.c."""
    for b in data:
        crc ^= b << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return crc


def _upper(name: str) -> str:
    return name.upper()


def _lit_row(values, fixed: bool) -> str:
    return ", ".join(c_int(int(v)) if fixed else c_float(float(v)) for v in values)


def golden_context(entry: dict, g) -> dict:
    """The C literals of one controller's golden vectors (``g``: a verify.golden.GoldenSet)."""
    fixed = entry["arithmetic"] == "fixed"
    if g.steps >= 32768:
        raise ValueError(f"{entry['name']}: {g.steps} golden steps (at most 32767: 16-bit indices)")
    c = {"name": entry["name"], "P": _upper(entry["name"]), "header": entry["header"],
         "state_type": entry["state_type"], "init": entry["init"], "step": entry["step"],
         "in_type": entry["input_type"], "fixed": fixed, "field": entry["debug"]["field"],
         "length": g.debug_length, "mode": g.mode, "steps": g.steps, "ties": g.ties_left_out,
         "segments": g.segments, "title": entry.get("title", entry["name"])}
    if not fixed and g.mode != "hash":
        for what, values in (("golden " + entry["debug"]["field"], g.debug), ("golden tolerance", g.bound)):
            v = np.asarray(values, dtype=float).ravel()
            bad = np.flatnonzero(~float32_fits(v))
            if bad.size:
                first = float(v[bad[0]])
                why = ": the network's weights are too large for float32" if entry["kind"] == "ann" else ""
                raise ValueError(f"{entry['name']}: its {what} reach {first:.6g}, beyond float32's range (the float "
                                 f"C would overflow to inf){why}")
    c["inputs"] = [_lit_row(row, fixed) for row in g.inputs]
    c["decisions"] = [str(int(u)) + "u" for u in g.decisions]
    if g.mode == "full":
        c["debug"] = [_lit_row(row, fixed) for row in g.debug]
        if not fixed:
            c["bound"] = [_lit_row(row, False) for row in g.bound]
    elif g.mode == "hash":
        c["debug"] = [f"0x{int(h):08X}UL" for h in g.debug]
    else:
        c["debug"] = [c_float(float(v)) for v in g.debug]
        c["bound"] = [c_float(float(v)) for v in g.bound]
    return c


def board_context(manifest: dict) -> dict:
    """Constants of the F28335 example's ISR, from the manifest (no literals in the example)."""
    p = manifest["plant"]
    ctls = manifest["controllers"]
    default = next((e for e in ctls if e["kind"] == "ann" and e["arithmetic"] == "fixed"), ctls[0])
    model = manifest.get("model") or {}
    model_rot = model.get("rotation") or p["rotation"]
    rows = []
    for e in ctls:
        rot = model_rot if e["kind"] == "ann" else p["rotation"]
        # built for a decision applied one period late: the network's training plant, the FS-MPC's options
        delayed = model.get("computation_delay") if e["kind"] == "ann" else manifest["mpc_options"]["delay_comp"]
        rows.append({"P": _upper(e["name"]), "name": e["name"], "header": e["header"], "fixed": e["arithmetic"] == "fixed",
                     "delay_comp": int(bool(delayed)),
                     "rotation_paper": int(rot == "paper"), "scale": c_float(e["inputs"][0]["scale"]),
                     "v_range": c_float(e["input_range"][2]), "i_range": c_float(e["input_range"][0])})
    return {"plant": {k: c_float(float(p[k])) for k in ("Ts", "f", "Vref", "Vdc", "L", "C")},
            "dtheta": c_float(2.0 * np.pi * float(p["f"]) * float(p["Ts"])), "controllers": rows,
            "default": next(r for r in rows if r["name"] == default["name"])}


def add_porting_kit(bundle, golden_sets) -> None:
    """Render the porting kit into ``bundle`` (a codegen.firmware.Bundle) and list it in its
    manifest (``porting_kit``): one golden set per controller, in manifest order."""
    env = environment()
    m = bundle.manifest
    entries = m["controllers"]
    by_name = {g.name: g for g in golden_sets}
    if sorted(by_name) != sorted(e["name"] for e in entries):
        raise ValueError("golden vectors and controllers differ")
    ctls = [golden_context(e, by_name[e["name"]]) for e in entries]
    modes = {(c["fixed"], c["mode"]) for c in ctls}
    ctx = {"version": m["generator_version"], "firmware_sha256": m["firmware_sha256"], "controllers": ctls,
           "need_f32_full": (False, "full") in modes, "need_hash": (True, "hash") in modes,
           "need_sum": (False, "sum") in modes, "need_abs": any(not c["fixed"] for c in ctls),
           "sha_bytes": [f"0x{b:02X}u" for b in bytes.fromhex(m["firmware_sha256"])],
           "pil": {"version": PIL_VERSION, "sof": f"0x{PIL_SOF:02X}u", "max_in": PIL_MAX_IN, "nak": f"0x{PIL_NAK:02X}u",
                   "hello": PIL_HELLO, "reset": PIL_RESET, "step": PIL_STEP, "selftest": PIL_SELFTEST,
                   "reply": f"0x{PIL_REPLY:02X}u", "name_len": PIL_TARGET_NAME_LEN},
           "board": board_context(m)}
    for name, tpl in (("annmpc_golden.h", "golden.h.j2"), ("annmpc_selftest.h", "selftest.h.j2"),
                      ("annmpc_selftest.c", "selftest.c.j2"), ("annmpc_pil_target.h", "pil_target.h.j2"),
                      ("annmpc_pil_target.c", "pil_target.c.j2"), ("annmpc_board.h", "board.h.j2")):
        bundle.files[name] = render(env, tpl, ctx)
    for h in PORTING_HEADERS:
        bundle.files[h] = (firmware_dir() / h).read_text(encoding="utf-8")
    m["porting_kit"] = {
        "files": list(PORTING_FILES), "selftest": {"entry": "annmpc_selftest_run", "header": "annmpc_selftest.h",
                                                   "controllers": {g.name: g.summary() for g in golden_sets},
                                                   "c28x_words": sum(g.c28x_words for g in golden_sets)},
        "pil": {"version": PIL_VERSION, "source": "annmpc_pil_target.c", "header": "annmpc_pil_target.h"},
        "board_header": "annmpc_board.h", "cycles_header": "annmpc_cycles.h"}
