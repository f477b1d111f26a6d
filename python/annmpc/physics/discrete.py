"""Exact zero-order-hold discretisation (the block-matrix exponential, never Euler).

The exponential is scipy's: :func:`expm` runs ``scipy.linalg.expm``'s own compiled kernel
(``scipy.linalg._matfuncs_expm``: Al-Mohy & Higham's Pade order and scaling choice, then the Pade
solve) and its squaring steps, without importing the ``scipy.linalg`` package, whose import
(scipy.sparse, the array-API layer, numpy.testing) costs about 0.2 s: more than a whole
``annmpc simulate`` run needs otherwise. The result is bit-for-bit ``scipy.linalg.expm``'s (a test
checks it on every plant matrix and on random ones); for a diagonal or triangular matrix, or a
scipy whose kernel is laid out differently, it simply calls ``scipy.linalg.expm``.
"""
from __future__ import annotations

import importlib.machinery
import importlib.util
import os
import sys

import numpy as np

_KERNEL_NAME = "scipy.linalg._matfuncs_expm"
_kernel_cache: list = []


def _kernel():
    """(pick_pade_structure, pade_UV_calc) from scipy's expm extension, or None."""
    if not _kernel_cache:
        found = None
        try:
            mod = sys.modules.get(_KERNEL_NAME)
            if mod is None:
                import scipy
                spec = importlib.machinery.PathFinder.find_spec(
                    _KERNEL_NAME, [os.path.join(os.path.dirname(scipy.__file__), "linalg")])
                if spec is not None and spec.loader is not None:
                    mod = importlib.util.module_from_spec(spec)
                    spec.loader.exec_module(mod)
                    sys.modules[_KERNEL_NAME] = mod      # scipy.linalg, imported later, reuses it
            if mod is not None:
                found = (mod.pick_pade_structure, mod.pade_UV_calc)
        except (ImportError, AttributeError, OSError):
            found = None
        _kernel_cache.append(found)
    return _kernel_cache[0]


def expm(a) -> np.ndarray:
    """Matrix exponential, identical to ``scipy.linalg.expm(a)`` for a real square matrix."""
    a = np.asarray(a, dtype=float)
    kernel = _kernel()
    if (kernel is not None and a.ndim == 2 and a.shape[0] == a.shape[1] and a.shape[0] > 1
            and np.any(np.tril(a, -1)) and np.any(np.triu(a, 1))):
        # scipy.linalg.expm's generic (neither triangular nor diagonal) case, step for step
        pick_pade_structure, pade_UV_calc = kernel
        work = np.empty((5,) + a.shape)
        work[0] = a
        m, s = pick_pade_structure(work)
        if m > 0 and pade_UV_calc(work, m) == 0:
            e = work[0]
            for _ in range(s):
                e = e @ e
            return np.array(e)
    from scipy.linalg import expm as scipy_expm     # the rare cases: its own handling, errors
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
