"""Plant: two-level inverter (ideal switches) + LC filter + load, in alpha-beta.

The inverter vector is constant over each controller period Ts. ``advance(vi)`` integrates one
period and returns the waveform at ``n_sub`` evenly spaced points inside it (the last one at Ts),
so metrics and plots see >= 10 points per Ts.

Linear loads (open circuit, resistive, RL) are exact: ZOH of the (augmented) linear system via the
block matrix exponential. The diode bridge is a switched linear model, see :class:`RectifierPlant`.
"""
from __future__ import annotations

import math

import numpy as np

from ..errors import ConfigError
from .discrete import zoh, zoh_trajectory
from .loads import RL, Load, OpenCircuit, Rectifier, Resistive
from .params import SystemParams

SQ3_2 = math.sqrt(3.0) / 2.0


class LinearPlant:
    """Exact ZOH of x = [if, vc] (+ io for RL), complex alpha-beta state.

    if' = (vi - vc - R_f if)/L ; vc' = (if - io)/C ; io = 0 | vc/R | state with L_load io' = vc - R io.
    """

    def __init__(self, params: SystemParams, load: Load, n_sub: int = 10):
        if n_sub < 1:
            raise ConfigError("n_sub must be >= 1")
        self.params, self.load, self.n_sub = params, load, int(n_sub)
        L, C, Rf = params.L, params.C, params.R_f
        if isinstance(load, (OpenCircuit, Resistive)):
            g = 0.0 if isinstance(load, OpenCircuit) else 1.0 / load.R
            A = np.array([[-Rf / L, -1.0 / L], [1.0 / C, -g / C]])
            B = np.array([1.0 / L, 0.0])
            self._io_row = np.array([0.0, g])           # io = io_row @ x
        elif isinstance(load, RL):
            A = np.array([[-Rf / L, -1.0 / L, 0.0],
                          [1.0 / C, 0.0, -1.0 / C],
                          [0.0, 1.0 / load.L_load, -load.R / load.L_load]])
            B = np.array([1.0 / L, 0.0, 0.0])
            self._io_row = np.array([0.0, 0.0, 1.0])
        else:
            raise ConfigError(f"LinearPlant cannot simulate a {type(load).__name__} load")
        self.A, self.B = A, B
        Phi, Gam = zoh_trajectory(A, B, params.Ts, self.n_sub)
        self._Phi = Phi                       # (n_sub, n, n)
        self._Gam = Gam[:, :, 0]              # (n_sub, n)
        # The same matrices promoted to complex once, as numpy would promote them on every step
        # against the complex state: the same values into the same kernels, so the same bits.
        self._Phi_c, self._Gam_c, self._io_row_c = (a.astype(complex) for a in (Phi, self._Gam, self._io_row))
        self.reset()

    def reset(self) -> None:
        self.x = np.zeros(self.A.shape[0], dtype=complex)

    def measure(self):
        """(if, vc, io) at the current sampling instant (complex)."""
        return self.x[0], self.x[1], complex(self._io_row_c @ self.x)

    def set_filter_state(self, i_f: complex, v_c: complex) -> None:
        """Start from this filter state, the load's own state (an RL current) at rest: the state
        a load sees when it is switched onto a running filter."""
        self.reset()
        self.x[0], self.x[1] = i_f, v_c

    def advance(self, vi: complex):
        """Apply vi for one Ts; returns (if, vc, io) arrays of length n_sub at t + j Ts/n_sub."""
        traj = self._Phi_c @ self.x                         # (n_sub, n)
        traj += self._Gam_c * vi
        self.x = traj[-1].copy()
        return traj[:, 0], traj[:, 1], traj @ self._io_row_c


class RectifierPlant:
    """LC filter feeding a three-phase diode bridge with R_nl || C_nl on its DC side.

    Model (documented choice, ideal diodes):
      * each AC phase k reaches the bridge through R_s + L_s; its line current i_k is a state;
      * a phase conducts through its upper diode (s_k = +1) while i_k > 0, its lower (s_k = -1)
        while i_k < 0, and is blocked (s_k = 0, i_k held at 0) otherwise;
      * the bridge's rails are n (unknown potential v_n w.r.t. the filter's star point) and
        p = n + v_d, v_d the DC capacitor voltage; sum(i_k) = 0 fixes v_n in every mode;
      * C_nl v_d' = i_p - v_d / R_nl with i_p the sum of currents through upper diodes.
    For a fixed conduction mode the circuit is linear and is integrated exactly (ZOH, cached per
    mode). The mode is re-evaluated at every substep boundary: a blocked phase starts to conduct
    when its filter voltage rises above v_p (or falls below v_n); a conducting phase whose current
    changes sign within the substep is clamped to zero (its diode blocks) and the remaining
    conducting currents are corrected to keep sum(i_k) = 0. That last step is the only
    approximation: it is first order in the substep, and results converge as the substep shrinks
    (tests halve it and compare THD).
    State vector (real): [if_a, if_b (alpha, beta), vc_alpha, vc_beta, i_a, i_b, i_c, v_d].
    """

    def __init__(self, params: SystemParams, load: Rectifier, n_sub: int = 20):
        if not isinstance(load, Rectifier):
            raise ConfigError("RectifierPlant needs a Rectifier load")
        if n_sub < 1:
            raise ConfigError("n_sub must be >= 1")
        self.params, self.load, self.n_sub = params, load, int(n_sub)
        self.h = params.Ts / self.n_sub
        self._cache: dict = {}
        # Phase filter voltages vc_k = Re(vc a^-k) and Clarke of the line currents, as matrices.
        self._Tinv = np.array([[1.0, 0.0], [-0.5, SQ3_2], [-0.5, -SQ3_2]])        # abc <- ab
        self._T = (2.0 / 3.0) * np.array([[1.0, -0.5, -0.5], [0.0, SQ3_2, -SQ3_2]])  # ab <- abc
        self.reset()

    def reset(self) -> None:
        self.x = np.zeros(8)

    def _matrices(self, mode):
        """Discrete (Ad, Bd) of one substep for conduction mode (s_a, s_b, s_c)."""
        hit = self._cache.get(mode)
        if hit is not None:
            return hit
        p, ld = self.params, self.load
        A = np.zeros((8, 8))
        B = np.zeros((8, 2))
        # filter inductor (alpha, beta): if' = (vi - vc - R_f if)/L
        for c in range(2):
            A[c, c] = -p.R_f / p.L
            A[c, 2 + c] = -1.0 / p.L
            B[c, c] = 1.0 / p.L
        # filter capacitor: vc' = (if - T i_abc)/C
        for c in range(2):
            A[2 + c, c] = 1.0 / p.C
            A[2 + c, 4:7] = -self._T[c] / p.C
        cond = [k for k in range(3) if mode[k] != 0]
        up = [k for k in cond if mode[k] > 0]
        if cond:
            n = len(cond)
            # v_n = [sum_K (vc_k - R_s i_k) - n_up v_d] / n, as a row over the state
            vn = np.zeros(8)
            for k in cond:
                vn[2:4] += self._Tinv[k] / n
                vn[4 + k] += -ld.R_s / n
            vn[7] += -len(up) / n
            for k in cond:
                row = np.zeros(8)
                row[2:4] = self._Tinv[k]          # vc_k
                row[4 + k] -= ld.R_s              # - R_s i_k
                row -= vn                         # - v_n
                if mode[k] > 0:
                    row[7] -= 1.0                 # - v_d (upper rail)
                A[4 + k] = row / ld.L_s
            for k in up:
                A[7, 4 + k] = 1.0 / ld.C_nl
        A[7, 7] = -1.0 / (ld.R_nl * ld.C_nl)
        hit = zoh(A, B, self.h)
        self._cache[mode] = hit
        return hit

    def _mode(self, x):
        """Conduction mode at the start of a substep (see class docstring)."""
        i = x[4:7]
        vc = self._Tinv @ x[2:4]
        vd = x[7]
        s = [1 if i[k] > 0 else (-1 if i[k] < 0 else 0) for k in range(3)]
        for _ in range(3):
            cond = [k for k in range(3) if s[k] != 0]
            if not cond:
                kmax, kmin = int(np.argmax(vc)), int(np.argmin(vc))
                if vc[kmax] - vc[kmin] > vd:
                    s[kmax], s[kmin] = 1, -1
                    continue
                break
            n_up = sum(1 for k in cond if s[k] > 0)
            vn = (sum(vc[k] - self.load.R_s * i[k] for k in cond) - n_up * vd) / len(cond)
            changed = False
            for k in range(3):
                if s[k] == 0:
                    if vc[k] > vn + vd:
                        s[k], changed = 1, True
                    elif vc[k] < vn:
                        s[k], changed = -1, True
            if not changed:
                break
        return tuple(s)

    def set_filter_state(self, i_f: complex, v_c: complex) -> None:
        """Start from this filter state with the bridge blocked and its DC capacitor discharged
        (the bridge switched onto a running filter)."""
        self.reset()
        self.x[0], self.x[1], self.x[2], self.x[3] = i_f.real, i_f.imag, v_c.real, v_c.imag

    def measure(self):
        x = self.x
        io = self._T @ x[4:7]
        return complex(x[0], x[1]), complex(x[2], x[3]), complex(io[0], io[1])

    def advance(self, vi: complex):
        u = np.array([vi.real, vi.imag])
        out = np.empty((self.n_sub, 8))
        x = self.x
        for j in range(self.n_sub):
            mode = self._mode(x)
            Ad, Bd = self._matrices(mode)
            x = Ad @ x + Bd @ u
            if any(mode):
                x = self._block_reversed(x, mode)
            out[j] = x
        self.x = x
        io = out[:, 4:7] @ self._T.T
        return out[:, 0] + 1j * out[:, 1], out[:, 2] + 1j * out[:, 3], io[:, 0] + 1j * io[:, 1]

    @staticmethod
    def _block_reversed(x, mode):
        """Diodes cannot conduct backwards: clamp reversed currents, keep sum(i) = 0."""
        i = x[4:7]
        live = [k for k in range(3) if mode[k] != 0]
        for _ in range(3):
            rev = [k for k in live if i[k] * mode[k] < 0]
            if not rev:
                break
            for k in rev:
                i[k] = 0.0
                live.remove(k)
            if len(live) < 2:
                for k in live:
                    i[k] = 0.0
                live = []
                break
            excess = sum(i[k] for k in live) / len(live)
            for k in live:
                i[k] -= excess
        x[4:7] = i
        return x


def make_plant(params: SystemParams, load: Load, n_sub: int | None = None):
    if isinstance(load, Rectifier):
        return RectifierPlant(params, load, n_sub or 20)
    return LinearPlant(params, load, n_sub or 10)
