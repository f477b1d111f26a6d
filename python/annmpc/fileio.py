"""File I/O. Output is atomic: write to a temporary file (or folder) beside the target, then rename
it over the target, so a crash or an error half-way leaves the previous file (or none) in place,
never a torn one. Every output path is checked before the work that fills it starts
(:func:`check_out_file`, :func:`check_out_dir`, :func:`check_plot`, :func:`check_generated_dir`),
and the writers check again as the last line of defence: a path that cannot be written is a
one-line :class:`ConfigError` (exit status 2), never a traceback.
A user's input file is read whole, once, with a one-line error if it cannot be.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import shutil
import sys
from pathlib import Path

from .errors import ConfigError

MANIFEST_SCHEMA = "annmpc.manifest/1"           # what a generated folder's manifest.json says it is
DEFAULT_FIRMWARE = Path("firmware_c") / "generated"      # what `make firmware` writes and the checks read
# The formats matplotlib (Agg) writes, picked by the file name's extension.
PLOT_FORMATS = ("png", "pdf", "svg", "svgz", "eps", "ps", "jpg", "jpeg", "tif", "tiff")


def is_number(v) -> bool:
    """A number read from JSON or TOML: an int or a float, not a bool (which Python counts as an int)."""
    return isinstance(v, (int, float)) and not isinstance(v, bool)


# ---------------------------------------------------------------- output paths, checked before the work
def regenerate_hint(folder) -> str:
    """How to (re)generate the firmware folder ``folder``: `make firmware` for the default one in
    annmpc's own tree (a Makefile here), else the annmpc command that writes that folder (the path
    quoted for a shell); "with the options it was generated with" when it exists already."""
    import shlex
    again = " (with the options it was generated with)" if (Path(folder) / "manifest.json").exists() else ""
    if Path(os.path.abspath(folder)) == Path(os.path.abspath(DEFAULT_FIRMWARE)) and Path("Makefile").is_file():
        return f"`make firmware`{' (with the PROFILE= / HORIZON= it was made with)' if again else ''}"
    return f"`annmpc firmware --out {shlex.quote(str(folder))}`{again}"


def _name(path, flag: str) -> str:
    return f"{flag} {path}" if flag else str(path)


def _creatable(folder: Path, name: str) -> None:
    """``folder`` is a directory or can be made: its nearest existing ancestor is a directory this
    process may write into (permissions, a read-only file system), checked before the work."""
    q = Path(folder)
    while not os.path.lexists(q) and q != q.parent:
        q = q.parent
    if os.path.lexists(q) and not q.is_dir():
        raise ConfigError(f"{name}: {q} is a file, not a folder")
    if os.path.isdir(q):
        _probe_write(q, name)


def _probe_write(folder: Path, name: str) -> None:
    """Create and remove an empty file in ``folder``: the one test that sees every reason a write
    fails (permissions, root on a pseudo file system such as /sys, a read-only mount, quotas of
    inodes), before the work instead of after it."""
    import tempfile
    try:
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=".annmpc-write-check-")
    except OSError as e:
        raise ConfigError(f"{name}: cannot write in {folder}: {e.strerror or e}") from None
    os.close(fd)
    with contextlib.suppress(OSError):
        os.unlink(tmp)


def _annmpc_manifest(folder: Path) -> dict | None:
    """The manifest of a folder annmpc generated (schema :data:`MANIFEST_SCHEMA`, generator
    "annmpc"), or None: no manifest.json, an unreadable one, or someone else's."""
    try:
        m = json.loads((Path(folder) / "manifest.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    ok = isinstance(m, dict) and m.get("schema") == MANIFEST_SCHEMA and m.get("generator") == "annmpc"
    return m if ok else None


def _inside_generated(path, name: str, *, include_self: bool) -> None:
    """Refuse a user's output inside a folder annmpc generated (``path`` itself too, with
    ``include_self``): the next `annmpc firmware` there would refuse the folder, or replace it and
    delete the output."""
    p = Path(os.path.abspath(path))
    for q in ([p] if include_self else []) + list(p.parents):
        if _annmpc_manifest(q) is not None:
            raise ConfigError(f"{name} is inside the generated folder {q}, which annmpc replaces as a whole: "
                              "write it elsewhere")


def same_file(a, b) -> bool:
    """Whether ``a`` and ``b`` name one file (when one does not exist yet: the same absolute path)."""
    try:
        return os.path.samefile(a, b)
    except OSError:                 # one of them does not exist (yet): compare the paths
        return os.path.abspath(a) == os.path.abspath(b)


def check_out_file(path, flag: str = "", *, suffix: str | None = None, inputs=()) -> Path:
    """The path of a file to write, checked before the work that fills it starts: not a directory,
    not one of the command's ``inputs`` (``(flag, path)`` pairs, None paths skipped), its folder
    exists or can be made, and (with ``suffix``) its name ends in ``suffix``. ``flag`` (``--out``)
    names the option in the one-line :class:`ConfigError`."""
    p = Path(path)
    name = _name(path, flag)
    if p.is_dir():
        raise ConfigError(f"{name} is a directory")
    for in_flag, in_path in inputs:
        if in_path is not None and same_file(p, Path(in_path)):
            raise ConfigError(f"{name} is the file {in_flag} reads: writing it would destroy the input")
    if suffix is not None and p.suffix.lower() != suffix:
        raise ConfigError(f"{name}: the file name must end in {suffix}")
    if flag:                                    # a user's option (annmpc's own writers know where they write)
        _inside_generated(p, name, include_self=False)   # before the write probe, which would sit inside it
    _creatable(p.parent, name)
    return p


def check_out_dir(path, flag: str = "") -> Path:
    """The path of a folder to write files into: an existing folder, or one that can be made."""
    p = Path(path)
    name = _name(path, flag)
    if os.path.lexists(p) and not p.is_dir():
        raise ConfigError(f"{name} is a file, not a folder")
    if flag:
        _inside_generated(p, name, include_self=True)
    _creatable(p, name)
    return p


def check_plot(path, flag: str = "--plot") -> Path:
    """The path of a figure: a file path (:func:`check_out_file`) whose extension names a format
    matplotlib writes (:data:`PLOT_FORMATS`)."""
    p = check_out_file(path, flag)
    if p.suffix.lower().lstrip(".") not in PLOT_FORMATS:
        raise ConfigError(f"{_name(path, flag)}: a figure's file name must end in "
                          f"{', '.join('.' + f for f in PLOT_FORMATS)} (the extension picks the format)")
    return p


def check_generated_dir(path, flag: str = "") -> Path:
    """The path of a folder that annmpc writes as a whole (:func:`atomic_dir` replaces it), checked
    before the work: it does not exist, is an empty folder, or is a folder annmpc generated and
    nobody changed since. That is: its ``manifest.json`` is an annmpc manifest (schema
    :data:`MANIFEST_SCHEMA`, generator "annmpc"), and every other entry is a file the manifest
    lists, with the sha256 it lists. Anything else is refused, because replacing the folder would
    delete it: a file; a folder without an annmpc manifest (the user's files); a generated folder
    holding files annmpc did not write or generated files edited since (a board header adapted by
    hand). Move them away or choose another folder."""
    p = Path(path)
    name = _name(path, flag)
    _inside_generated(p, name, include_self=False)
    if not os.path.lexists(p):
        _creatable(p.parent, name)
        return p
    if not p.is_dir():
        raise ConfigError(f"{name} is a file, not a folder: annmpc writes a whole folder there")
    _probe_write(Path(os.path.realpath(p)).parent, name)     # atomic_dir builds the new folder beside it
    entries = sorted(e.name for e in p.iterdir())
    if not entries:
        return p
    refuse = f"{name} is not empty and"
    m = _annmpc_manifest(p)
    if m is None or not isinstance(m.get("files"), dict):
        raise ConfigError(f"{refuse} not a folder annmpc generated (no annmpc manifest.json): replacing it "
                          f"would delete its contents; choose a new or empty folder")
    files = m["files"]
    foreign = [e for e in entries if e != "manifest.json" and e not in files]
    if foreign:
        more = f" and {len(foreign) - 3} more" if len(foreign) > 3 else ""
        one = len(foreign) == 1
        raise ConfigError(f"{refuse} holds {len(foreign)} entr{'y' if one else 'ies'} annmpc did not write "
                          f"({', '.join(foreign[:3])}{more}): regenerating would delete {'it' if one else 'them'}; "
                          f"move {'it' if one else 'them'} away or choose another folder")
    for e in entries:
        f = p / e
        if e in files and (not f.is_file() or hashlib.sha256(f.read_bytes()).hexdigest() != files[e]):
            raise ConfigError(f"{refuse} its {e} was changed after annmpc wrote it (the sha256 in manifest.json "
                              f"differs): regenerating would lose the change; move it away or choose another folder")
    return p


def _umask() -> int:
    m = os.umask(0)
    os.umask(m)
    return m


def _cannot(path, e: OSError) -> ConfigError:
    return ConfigError(f"cannot write {path}: {e.strerror or e}")


@contextlib.contextmanager
def atomic_path(path, suffix: str | None = None):
    """Yield a temporary path in the target's folder; on success rename it onto ``path``.

    ``suffix`` defaults to the target's own (matplotlib and numpy pick formats by extension).
    A path that cannot be written (a directory, a file where its folder should be, no space) is a
    one-line :class:`ConfigError`; the commands check their outputs before the work
    (:func:`check_out_file`), this is the last line of defence.
    """
    import tempfile  # here, not at import: every command's start-up would pay for it
    path = Path(path)
    check_out_file(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=path.suffix if suffix is None else suffix,
                                   dir=path.parent)
    except OSError as e:
        raise _cannot(path, e) from None
    os.close(fd)
    os.chmod(tmp, 0o666 & ~_umask())        # mkstemp makes 0600; follow the umask like open() does
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    except BaseException as e:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        if isinstance(e, OSError):
            raise _cannot(path, e) from None
        raise


@contextlib.contextmanager
def atomic_dir(target):
    """Yield a fresh temporary folder beside ``target``; on success it replaces ``target``.

    ``target`` must pass :func:`check_generated_dir` (checked here, and again just before the
    swap): a folder annmpc did not write, or one with files added or edited, is never replaced.
    The new folder gets the mode a plain mkdir gives (0o777 & ~umask; mkdtemp makes 0700). On any
    error the temporary folder is removed and ``target`` is left as it was.
    """
    import tempfile
    target = Path(target)
    if target.is_symlink():
        # a link (e.g. generated/ linked into a CCS project): replace the folder it points to and
        # keep the link; replacing the link itself would leave the project on the stale folder
        target = Path(os.path.realpath(target))
    check_generated_dir(target)
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.new-", dir=target.parent))
    except OSError as e:
        raise _cannot(target, e) from None
    try:
        yield tmp
        os.chmod(tmp, 0o777 & ~_umask())
        check_generated_dir(target)             # nothing was added to it while the folder was made
        old = None
        if target.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{target.name}.old-", dir=target.parent))
            os.rmdir(old)
            os.replace(target, old)
        try:
            os.replace(tmp, target)
        except OSError:
            if old is not None:
                os.replace(old, target)         # put the previous folder back
            raise
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException as e:
        shutil.rmtree(tmp, ignore_errors=True)
        if isinstance(e, OSError):
            raise _cannot(target, e) from None
        raise


def jsonable(o):
    """A copy of ``o`` that json can write as standard JSON: numpy scalars become Python numbers,
    tuples lists, and NaN/Inf null (JSON has no token for them)."""
    if isinstance(o, dict):
        return {k: jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [jsonable(v) for v in o]
    if isinstance(o, float) and not math.isfinite(o):
        return None
    if hasattr(o, "item") and callable(o.item):
        return jsonable(o.item())
    return o


def read_input(path, what: str = "") -> bytes:
    """The bytes of a user's input file; a :class:`ConfigError` "cannot read <what> <path>: <why>"
    if it cannot be read."""
    try:
        return Path(path).read_bytes()
    except OSError as e:
        raise ConfigError(f"cannot read {what + ' ' if what else ''}{path}: {e.strerror or e}") from None


def write_bytes(path, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_text(path, text: str) -> None:
    write_bytes(path, text.encode("utf-8"))


def write_json(path, obj) -> None:
    write_text(path, json.dumps(obj, indent=2, sort_keys=False) + "\n")


# ---------------------------------------------------------------- the content-keyed cache folder
CACHE_PATTERNS = ("dataset*-*.npz", "model*-*.json", "hardware-h*-*.json", "hardware-h*-dataset-*.npz")
DEFAULT_CACHE_MB = 1000.0        # ANNMPC_CACHE_MB overrides; 0 keeps everything


def cache_limit_bytes() -> float:
    """The cache folder's size limit (bytes) from ANNMPC_CACHE_MB (default 1000 MB; 0: no limit).
    A value that is not a number >= 0 is an error, not a silent default."""
    raw = os.environ.get("ANNMPC_CACHE_MB", "").strip()
    if not raw:
        return DEFAULT_CACHE_MB * 1e6
    try:
        mb = float(raw)
    except ValueError:
        mb = -1.0
    if not mb >= 0 or math.isinf(mb):
        raise ConfigError(f"ANNMPC_CACHE_MB must be a number of megabytes >= 0, got {raw!r}")
    return mb * 1e6


def touch(path) -> None:
    """Mark a cache entry as just used (its mtime orders the pruning)."""
    with contextlib.suppress(OSError):
        os.utime(path)


BUILD_CACHE_ENTRIES = 100        # compiled SIL builds kept per folder (~0.1 MB each)
BUILD_CACHE_MIN_AGE_S = 3600.0   # an entry used within the last hour is never removed


def prune_build_dirs(root, pattern: str, *, keep_newest: int = BUILD_CACHE_ENTRIES,
                     min_age_s: float = BUILD_CACHE_MIN_AGE_S, now: float | None = None) -> list:
    """Remove the subfolders of ``root`` matching ``pattern`` beyond the ``keep_newest`` most
    recently used (folder mtime, see :func:`touch`), except those used within ``min_age_s``: a
    concurrent run (a pytest worker, a second SIL) may be about to load one. For the content-keyed
    build caches under ~/.cache/annmpc, which are rebuilt when missing. Returns the removed paths."""
    import time
    now = time.time() if now is None else now
    entries = []
    for p in Path(root).glob(pattern):
        with contextlib.suppress(OSError):
            if p.is_dir():
                entries.append((p.stat().st_mtime, str(p), p))
    entries.sort(reverse=True)                                      # newest first
    removed = []
    for mtime, _name, p in entries[keep_newest:]:
        if now - mtime >= min_age_s:
            shutil.rmtree(p, ignore_errors=True)
            removed.append(p)
    return removed


def prune_cache(cache, limit_bytes: float | None = None, keep=()) -> list:
    """Delete the least recently used cache entries (annmpc's own file patterns only) until the
    folder's entries total at most ``limit_bytes`` (default :func:`cache_limit_bytes`; 0: keep
    everything). The entries in ``keep`` (just written or used) are never deleted. Every entry is
    a content-keyed result that annmpc rebuilds when it is missing. Returns the deleted paths."""
    limit = cache_limit_bytes() if limit_bytes is None else float(limit_bytes)
    if limit <= 0:
        return []
    cache = Path(cache)
    keep = {Path(p).resolve() for p in keep}
    entries = []
    for pattern in CACHE_PATTERNS:
        for p in cache.glob(pattern):
            with contextlib.suppress(OSError):
                st = p.stat()
                entries.append((st.st_mtime, st.st_size, p))
    entries.sort(key=lambda e: (-e[0], str(e[2])))                  # newest first
    total, deleted = 0, []
    for _mtime, size, p in entries:
        total += size
        if total > limit and p.resolve() not in keep:
            with contextlib.suppress(OSError):
                p.unlink()
                deleted.append(p)
                total -= size
    return deleted


def read_cached(path, load):
    """A cache entry read with ``load(path)``, or None when there is none or it cannot be read.
    An entry that does not load (truncated by a crash or a full disk, edited, not what its name
    says) is reported on stderr in one line and treated as missing: the caller rebuilds it, and
    writing the new entry (atomically) replaces the bad file."""
    path = Path(path)
    if not path.is_file():
        return None
    try:
        return load(path)
    except (ConfigError, OSError, ValueError, KeyError, TypeError, AttributeError):
        print(f"annmpc: cache entry {path} is corrupt: rebuilding", file=sys.stderr, flush=True)
        return None
