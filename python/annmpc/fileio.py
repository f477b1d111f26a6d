"""File I/O. Output is atomic: write to a temporary file beside the target, then rename over it,
so a crash or an error half-way leaves the previous file (or none) in place, never a torn one.
A user's input file is read whole, once, with a one-line error if it cannot be.
"""
from __future__ import annotations

import contextlib
import json
import math
import os
from pathlib import Path


@contextlib.contextmanager
def atomic_path(path, suffix: str | None = None):
    """Yield a temporary path in the target's folder; on success rename it onto ``path``.

    ``suffix`` defaults to the target's own (matplotlib and numpy pick formats by extension).
    """
    import tempfile  # here, not at import: every command's start-up would pay for it
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=path.suffix if suffix is None else suffix,
                               dir=path.parent)
    os.close(fd)
    os.chmod(tmp, 0o666 & ~_umask())        # mkstemp makes 0600; follow the umask like open() does
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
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


def _umask() -> int:
    m = os.umask(0)
    os.umask(m)
    return m


def read_input(path, what: str = "") -> bytes:
    """The bytes of a user's input file; a :class:`ConfigError` "cannot read <what> <path>: <why>"
    if it cannot be read."""
    from .errors import ConfigError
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
    from .errors import ConfigError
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
