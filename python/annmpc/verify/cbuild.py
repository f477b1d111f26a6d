"""Build the controllers listed in a manifest into a Python extension with cffi (API mode).

Cached by the manifest's file hashes and the compiler flags; every distinct build gets a unique
module name, because a loaded extension cannot be reloaded in the same process.
"""
from __future__ import annotations

import contextlib
import hashlib
import importlib.util
import io
import json
import os
import shutil
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

from ..errors import ConfigError
from ..fileio import MANIFEST_SCHEMA, is_number, prune_build_dirs, regenerate_hint, touch

DEFAULT_CFLAGS = ("-std=c99", "-O2")
_LOADED: dict = {}


@dataclass
class BuiltControllers:
    ffi: object
    lib: object
    manifest: dict
    directory: Path

    def entry(self, name: str) -> dict:
        for c in self.manifest["controllers"]:
            if c["name"] == name:
                return c
        raise ConfigError(f"controller {name!r} is not in the manifest "
                          f"(have: {', '.join(c['name'] for c in self.manifest['controllers'])})")


def read_manifest(directory, *, check_files: bool = True) -> dict:
    """The folder's manifest.json, its shape checked; ``check_files``: and every file it lists
    against its sha256 (False: a folder whose C was edited for a port still gives its network)."""
    d = Path(directory)
    path = d / "manifest.json"
    if d.exists() and not d.is_dir():
        raise ConfigError(f"{d} is a file: a generated firmware folder is wanted (the folder `annmpc firmware` "
                          f"writes, with manifest.json in it)")
    try:
        m = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"no manifest.json in {d}: run {regenerate_hint(d)} first") from None
    except json.JSONDecodeError as e:
        raise ConfigError(f"{path} is not valid JSON (line {e.lineno}, column {e.colno}: {e.msg}): "
                          f"regenerate with {regenerate_hint(d)}") from None
    if not isinstance(m, dict) or m.get("schema") != MANIFEST_SCHEMA:
        raise ConfigError(f"{path}: unknown manifest schema {m.get('schema') if isinstance(m, dict) else m!r}")
    _check_manifest_shape(m, f"{path}", f"regenerate with {regenerate_hint(d)}")
    for name, digest in (m["files"].items() if check_files else ()):
        f = d / name
        if not f.is_file() or hashlib.sha256(f.read_bytes()).hexdigest() != digest:
            raise ConfigError(f"{f} is missing or does not match manifest.json: regenerate with {regenerate_hint(d)}")
    return m


# What the readers of a manifest index, with the types annmpc writes (a hand-edited manifest with
# another shape is a one-line error here, not a traceback in whichever reader trips on it)
_MANIFEST_FIELDS = {"files": dict, "controllers": list, "plant": dict, "mpc_options": dict}
_CONTROLLER_FIELDS = {"name": str, "kind": str, "arithmetic": str, "title": str, "header": str, "sources": list,
                      "state_type": str, "init": str, "step": str, "input_type": str, "inputs": list,
                      "input_range": list, "debug": dict, "ops": dict, "context": dict}


def _check_manifest_shape(m: dict, where: str, fix: str) -> None:
    def bad(what: str):
        return ConfigError(f"{where}: {what} is not what annmpc writes (edited by hand?): {fix}")

    for k, t in _MANIFEST_FIELDS.items():
        if not isinstance(m.get(k), t):
            raise bad(f"{k!r}")
    if not isinstance(m.get("firmware_sha256", ""), str):   # absent from a SIL's regenerated MPC
        raise bad("'firmware_sha256'")
    if not all(isinstance(k, str) and isinstance(v, str) for k, v in m["files"].items()):
        raise bad("'files'")
    if not m["controllers"]:
        raise bad("an empty 'controllers'")
    for i, c in enumerate(m["controllers"]):
        if not isinstance(c, dict):
            raise bad(f"controllers[{i}]")
        for k, t in _CONTROLLER_FIELDS.items():
            if not isinstance(c.get(k), t):
                raise bad(f"controllers[{i}].{k}")
        if c["kind"] not in ("ann", "fsmpc") or c["arithmetic"] not in ("float32", "fixed"):
            raise bad(f"controllers[{i}] kind / arithmetic")
        dbg = c["debug"]
        if not (isinstance(dbg.get("field"), str) and isinstance(dbg.get("length"), int) and dbg["length"] > 0
                and all(isinstance(s, str) for s in c["sources"])
                and all(is_number(x) for x in c["input_range"])):
            raise bad(f"controllers[{i}] debug / sources / input_range")


def _cdef(m: dict) -> str:
    parts = []
    for c in m["controllers"]:
        num = "float" if c["arithmetic"] == "float32" else "int32_t"
        dbg = c["debug"]
        applied = " uint16_t applied;" if c.get("applied_field") else ""
        parts.append(f"typedef struct {{ {num} {dbg['field']}[{dbg['length']}];{applied} ...; }} {c['state_type']};")
        parts.append(f"void {c['init']}({c['state_type']} *s);")
        parts.append(f"uint16_t {c['step']}({c['state_type']} *s, const {c['input_type']} in[8]);")
    return "\n".join(parts)


def build(directory, *, cflags=DEFAULT_CFLAGS, build_root=None, quiet=True, extra_sources=()) -> BuiltControllers:
    """Compile (or reuse) the extension for the manifest in ``directory``; ``extra_sources``: more C
    files linked in (the tests' translation of the C28x assembly)."""
    import cffi
    d = Path(directory).resolve()
    m = read_manifest(d)
    extra = [str(Path(p).resolve()) for p in extra_sources]
    digests = [hashlib.sha256(Path(p).read_bytes()).hexdigest() for p in extra]
    key = hashlib.sha256(json.dumps([m["files"], list(cflags), sys.version, digests],
                                    sort_keys=True).encode()).hexdigest()[:16]
    modname = f"_annmpc_ctl_{key}"
    if modname in _LOADED:
        return _LOADED[modname]
    root = Path(build_root or os.environ.get("ANNMPC_BUILD_DIR", Path.home() / ".cache" / "annmpc" / "cffi"))
    out = root / modname
    out.mkdir(parents=True, exist_ok=True)
    so = next(out.glob(f"{modname}*.so"), None)
    touch(out)                                  # the pruning below keeps the recently used
    if so is None:
        prune_build_dirs(root, "_annmpc_ctl_*")
        ffi = cffi.FFI()
        ffi.cdef(_cdef(m))
        includes = "\n".join(f'#include "{c["header"]}"' for c in m["controllers"])
        sources = [str(d / s) for c in m["controllers"] for s in c["sources"]] + extra
        ffi.set_source(modname, includes, sources=sources, include_dirs=[str(d)],
                       extra_compile_args=list(cflags))
        # Build in a private folder and move the finished .so into place: another process (a
        # pytest worker, a second SIL) that finds the same cache entry never loads a half-linked
        # library.
        tmp = Path(tempfile.mkdtemp(prefix=".build-", dir=out))
        try:
            if quiet:
                with contextlib.redirect_stdout(io.StringIO()):
                    built_so = Path(ffi.compile(tmpdir=str(tmp), verbose=False))
            else:
                built_so = Path(ffi.compile(tmpdir=str(tmp), verbose=True))
            so = out / built_so.name
            os.replace(built_so, so)
        except Exception as e:   # distutils/setuptools CompileError and friends
            msg = str(e).strip().splitlines()
            raise ConfigError(f"compiling the generated controllers failed: {msg[-1] if msg else e}") from None
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    spec = importlib.util.spec_from_file_location(modname, so)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    built = BuiltControllers(mod.ffi, mod.lib, m, d)
    _LOADED[modname] = built
    return built


def quantise(x, scales) -> list:
    """Physical inputs -> the integers the fixed ABI expects: round(x * scale) (half to even),
    saturated to int32; NaN -> 0 (an ADC never produces NaN)."""
    out = []
    for v, s in zip(x, scales):
        if v != v:
            out.append(0)
            continue
        q = round(float(v) * s) if abs(v) < 1e300 else (1 if v > 0 else -1) * 2**40
        out.append(max(-2**31, min(2**31 - 1, int(q))))
    return out


class CControllerBase:
    """The C controller protocol of the lockstep, wherever the C runs (cffi on the host, the
    emulated Cortex-M4F, a PIL target): ``entry`` (the manifest's), ``name``, ``kind``, ``fixed``,
    ``quantise``, ``step`` (physical inputs) and, from each target, ``reset``, ``step_raw`` (the
    C ABI's inputs) and ``debug``."""

    def __init__(self, entry: dict):
        self.entry = entry
        self.name, self.kind = entry["name"], entry["kind"]
        self.fixed = entry["arithmetic"] == "fixed"
        self.scales = [i["scale"] for i in entry["inputs"]]

    def quantise(self, x):
        return quantise(x, self.scales)

    def step(self, x) -> int:
        return self.step_raw(self.quantise(x) if self.fixed else [float(v) for v in x])


def is_c_controller(obj) -> bool:
    return isinstance(obj, CControllerBase)


class CController(CControllerBase):
    """One compiled controller behind the Python controller protocol (reset / step)."""

    def __init__(self, built: BuiltControllers, name: str):
        super().__init__(built.entry(name))
        self.ffi, self.lib = built.ffi, built.lib
        self.state = self.ffi.new(f"{self.entry['state_type']} *")
        self.buf = self.ffi.new(f"{self.entry['input_type']}[8]")
        self._init = getattr(self.lib, self.entry["init"])
        self._step = getattr(self.lib, self.entry["step"])
        self.reset()

    def reset(self) -> None:
        self._init(self.state)

    def step_raw(self, x) -> int:
        for i in range(8):
            self.buf[i] = x[i]
        return int(self._step(self.state, self.buf))

    def sync(self, u: int) -> None:
        """Tell the controller the vector really applied (when another controller drove the
        plant): written into the state's ``applied`` field, where the controller has one."""
        if self.entry.get("applied_field"):
            self.state.applied = int(u)

    def debug(self):
        field = self.entry["debug"]["field"]
        return list(getattr(self.state, field))
