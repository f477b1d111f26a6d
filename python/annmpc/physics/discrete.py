"""Exact zero-order-hold discretisation (the block-matrix exponential, never Euler).

The exponential is scipy's: :func:`expm` runs ``scipy.linalg.expm``'s own compiled kernel
(``scipy.linalg._matfuncs_expm``: Al-Mohy & Higham's Pade order and scaling choice, then the Pade
solve) and its squaring steps, without importing the ``scipy.linalg`` package, whose import
(scipy.sparse, the array-API layer, numpy.testing) costs about 0.2 s: more than a whole
``annmpc simulate`` run needs otherwise. The result is bit-for-bit ``scipy.linalg.expm``'s (tests
check it on every plant matrix and on random ones, in a process that never imported
scipy.linalg). The shortcut is taken only with the kernel layout it was checked against
(scipy >= 1.17, whose kernel is plain C: older ones are Cython that imports scipy.linalg itself,
and their pade_UV_calc has another signature) and after a self-check against a closed form; for
any other scipy, any failure, a diagonal or triangular matrix, or an input that is not a real
float64 square matrix it simply calls ``scipy.linalg.expm``.
"""
from __future__ import annotations

import importlib.machinery
import importlib.util
import math
import os
import sys
import threading

import numpy as np

_KERNEL_NAME = "scipy.linalg._matfuncs_expm"
_KERNEL_MIN_SCIPY = (1, 17)
_kernel_lock = threading.Lock()
_kernel_cache: list = []


def _version_tuple(text: str) -> tuple:
    parts = []
    for p in text.split(".")[:2]:
        digits = "".join(ch for ch in p if ch.isdigit())
        parts.append(int(digits) if digits else 0)
    return tuple(parts)


def _scipy_dir():
    """(scipy's package folder, its version) without running scipy's ``__init__`` (which imports
    subprocess and friends: about 10 ms), from the ``version = "..."`` line of its generated
    ``version.py``; with the package imported when that file cannot be read that way."""
    mod = sys.modules.get("scipy")
    if mod is not None:                              # already imported: that one, whatever its finder
        return os.path.dirname(mod.__file__), _version_tuple(mod.__version__)
    spec = importlib.machinery.PathFinder.find_spec("scipy")
    if spec is not None and spec.origin:
        folder = os.path.dirname(spec.origin)
        try:
            with open(os.path.join(folder, "version.py"), encoding="utf-8") as fh:
                for line in fh:
                    if line.startswith("version = ") and line.count('"') == 2:
                        return folder, _version_tuple(line.split('"')[1])
        except OSError:
            pass
    import scipy
    return os.path.dirname(scipy.__file__), _version_tuple(scipy.__version__)


def _load_kernel():
    """(pick_pade_structure, pade_UV_calc) of scipy's expm extension, or None."""
    folder, version = _scipy_dir()
    if version < _KERNEL_MIN_SCIPY:
        return None
    mod = sys.modules.get(_KERNEL_NAME)
    if mod is None:
        spec = importlib.machinery.PathFinder.find_spec(_KERNEL_NAME, [os.path.join(folder, "linalg")])
        if spec is None or spec.loader is None:
            return None
        mod = importlib.util.module_from_spec(spec)
        sys.modules[_KERNEL_NAME] = mod              # the importlib recipe: scipy.linalg reuses it
        try:
            spec.loader.exec_module(mod)
        except BaseException:
            sys.modules.pop(_KERNEL_NAME, None)
            raise
    kernel = (mod.pick_pade_structure, mod.pade_UV_calc)
    t = 0.7                                          # self-check: exp of a rotation generator
    e = _kernel_expm(np.array([[0.0, -t], [t, 0.0]]), kernel)
    ref = np.array([[math.cos(t), -math.sin(t)], [math.sin(t), math.cos(t)]])
    if e is None or not np.allclose(e, ref, rtol=0, atol=1e-14):
        return None
    return kernel


def _kernel():
    with _kernel_lock:
        if not _kernel_cache:
            try:
                found = _load_kernel()
            except Exception:                        # any scipy that does not fit: the public path
                found = None
            _kernel_cache.append(found)
        return _kernel_cache[0]


def _kernel_expm(a: np.ndarray, kernel):
    """scipy.linalg.expm's generic (neither triangular nor diagonal) case, step for step; None
    if the kernel refuses."""
    pick_pade_structure, pade_UV_calc = kernel
    work = np.empty((5,) + a.shape)
    work[0] = a
    try:
        m, s = pick_pade_structure(work)
        if m <= 0 or pade_UV_calc(work, m) != 0:
            return None
    except (TypeError, ValueError):
        return None
    e = work[0]
    for _ in range(s):
        e = e @ e
    return np.array(e)


def expm(a) -> np.ndarray:
    """Matrix exponential, identical to ``scipy.linalg.expm(a)``."""
    a = np.asarray(a)
    if (a.dtype == np.float64 and a.ndim == 2 and a.shape[0] == a.shape[1] and a.shape[0] > 1
            and np.any(np.tril(a, -1)) and np.any(np.triu(a, 1))):
        kernel = _kernel()
        if kernel is not None:
            e = _kernel_expm(a, kernel)
            if e is not None:
                return e
    from scipy.linalg import expm as scipy_expm     # the other cases: its own handling, errors
    return scipy_expm(a)


def zoh(A: np.ndarray, B: np.ndarray, h: float):
    """Return (Ad, Bd) with x(t+h) = Ad x(t) + Bd u for u constant over [t, t+h].

    Uses expm([[A, B], [0, 0]] h) = [[Ad, Bd], [0, I]].
    """
    A = np.atleast_2d(np.asarray(A, dtype=float))
    B = np.asarray(B, dtype=float)
    if B.ndim == 1:
        B = B[:, None]
    n, m = A.shape[0], B.shape[1]
    M = np.zeros((n + m, n + m))
    M[:n, :n] = A
    M[:n, n:] = B
    E = expm(M * h)
    return E[:n, :n], E[:n, n:]


def zoh_trajectory(A: np.ndarray, B: np.ndarray, h: float, n_sub: int):
    """(Phi, Gam) of shape (n_sub, n, n), (n_sub, n, m): state at t + j h / n_sub, j = 1..n_sub.

    Computed from one substep by repeated products, which is exact for the ZOH system
    (the input is constant over the whole step).
    """
    Ad, Bd = zoh(A, B, h / n_sub)
    n = Ad.shape[0]
    Phi = np.empty((n_sub, n, n))
    Gam = np.empty((n_sub, n, Bd.shape[1]))
    P, G = np.eye(n), np.zeros_like(Bd)
    for j in range(n_sub):
        P, G = Ad @ P, Ad @ G + Bd
        Phi[j], Gam[j] = P, G
    return Phi, Gam
