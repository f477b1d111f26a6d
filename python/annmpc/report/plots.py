"""Figures (matplotlib, Agg backend, written atomically; the path's extension picks the format)."""
from __future__ import annotations

import numpy as np

from ..fileio import atomic_path, check_plot


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def title_lines(title: str, width: int = 95) -> str:
    """The title wrapped at its " | " separators only, so no value is split from its unit; a part
    longer than ``width`` stays whole on its own line."""
    lines: list[str] = []
    for part in title.split(" | "):
        if lines and len(lines[-1]) + 3 + len(part) <= width:
            lines[-1] += " | " + part
        else:
            lines.append(part)
    return "\n".join(lines)


def waveforms(res, path, *, cycles: float = 2.0, title: str = "", overlay=None, overlay_label: str = "",
              thd_start: float | None = None) -> None:
    """Like the paper's Fig. 7: three-phase vc against its reference, io and if over ``cycles``
    fundamental cycles: from ``thd_start`` (the window the THD is computed on, named on the time
    axis) when given, else the last ones. ``overlay`` is a second SimResult drawn dotted (SIL)."""
    check_plot(path, "")
    plt = _plt()
    p = res.params
    if thd_start is not None:
        t0, t1 = thd_start, thd_start + cycles / p.f
    else:
        t0, t1 = res.t_fine[-1] - cycles / p.f, res.t_fine[-1]
    m = (res.t_fine >= t0 - 1e-12) & (res.t_fine <= t1 + 1e-12)
    t_ms = res.t_fine[m] * 1e3
    fig, axes = plt.subplots(3, 1, figsize=(9.5, 8), sharex=True)
    colors = ("tab:red", "tab:green", "tab:blue")
    vc, vr, io, i_f = res.phase("vc"), res.phase("vref"), res.phase("io"), res.phase("if")
    for k, name in enumerate("abc"):
        axes[0].plot(t_ms, vc[k][m], color=colors[k], lw=1.0, label=f"v_c{name}")
        axes[1].plot(t_ms, io[k][m], color=colors[k], lw=1.0, label=f"i_o{name}")
        axes[2].plot(t_ms, i_f[k][m], color=colors[k], lw=0.8, label=f"i_f{name}")
    for k in range(3):                           # the references after the phases: one legend entry
        axes[0].plot(t_ms, vr[k][m], color="k", lw=0.7, ls="--", label="reference v*_c" if k == 0 else None)
    if overlay is not None:
        mo = (overlay.t_fine >= t0 - 1e-12) & (overlay.t_fine <= t1 + 1e-12)
        axes[0].plot(overlay.t_fine[mo] * 1e3, overlay.phase("vc")[0][mo], color="m", lw=0.8, ls=":",
                     label=overlay_label or "overlay v_ca")
    axes[0].set_ylabel("output voltage [V]")
    axes[1].set_ylabel("output current [A]")
    axes[2].set_ylabel("filter current [A]")
    axes[2].set_xlabel("t [ms]" + (f" ({cycles:g} cycles from {thd_start * 1e3:g} ms, where the THD window starts)"
                                   if thd_start is not None else f" (the last {cycles:g} cycles)"))
    for ax in axes:
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7, borderaxespad=0.0)   # beside, not on, the peaks
    if title:
        axes[0].set_title(title_lines(title), fontsize=8)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)


def plot_history(result, path, title: str = "") -> None:
    """Training curves of a :class:`annmpc.learn.train.TrainResult`: cross-entropy and accuracy per
    epoch, train/val/test, best epoch marked."""
    check_plot(path, "")
    plt = _plt()
    h = result.history
    ep = np.arange(len(h["train_loss"]))
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    for p, c in (("train", "tab:blue"), ("val", "tab:green"), ("test", "tab:red")):
        a1.plot(ep, h[f"{p}_loss"], color=c, lw=1.0, label=p)
        a2.plot(ep, h[f"{p}_acc"], color=c, lw=1.0, label=p)
    be = result.metrics["best_epoch"]
    for ax in (a1, a2):
        ax.axvline(be, color="k", ls=":", lw=0.8, label=f"best epoch {be}" if ax is a1 else None)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    a1.set_yscale("log")
    a1.set_ylabel("loss [nats/sample]")             # cross-entropy (+ alpha KL with soft targets)
    a2.set_ylabel("accuracy")
    a2.set_xlabel("epoch")
    if title:
        a1.set_title(title, fontsize=9)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)
