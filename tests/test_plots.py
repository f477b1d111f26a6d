"""The waveform figure: which window it draws, where its legends sit, how its title wraps."""
import numpy as np
import pytest

from annmpc.control.mpc import FSMPC, MPCOptions
from annmpc.physics import simulate as sim
from annmpc.physics.loads import Resistive
from annmpc.physics.params import SystemParams
from annmpc.report import plots


def test_title_wraps_only_at_separators():
    parts = ["ann | T1: R = 10 ohm", "Ts=25 us, L=3.5 mH, C=50 uF, Vdc=500 V", "THD=1.234 %"]
    title = " | ".join(parts)
    out = plots.title_lines(title, width=45)
    lines = out.split("\n")
    assert all(" | ".join(lines).count(p) == 1 for p in parts)        # every part whole, none split
    assert " | ".join(lines) == title
    assert len(lines) == 3                                                # 20+3+38 > 45, 38+3+11 > 45
    assert plots.title_lines(title, width=200) == title                   # one line when it fits
    assert plots.title_lines("x" * 300, width=95) == "x" * 300            # a long part is not cut


@pytest.fixture
def captured(monkeypatch):
    """The figures waveforms() draws, kept open instead of closed."""
    plt = plots._plt()
    figs = []
    monkeypatch.setattr(plt, "close", lambda fig: figs.append(fig))
    yield figs
    for f in figs:
        plt.figure(f.number)
        plt.clf()


def _run():
    p = SystemParams()
    return sim.run(p, Resistive(10.0), FSMPC(p, MPCOptions()), 0.1, n_sub=2)


def test_waveforms_draws_the_thd_window_or_the_last_cycles(tmp_path, captured):
    res = _run()
    f = res.params.f
    plots.waveforms(res, tmp_path / "a.png", thd_start=0.05, title="x")
    plots.waveforms(res, tmp_path / "b.png")
    (fa, fb) = captured
    xa = fa.axes[0].lines[0].get_xdata()
    xb = fb.axes[0].lines[0].get_xdata()
    assert xa.min() == pytest.approx(50.0, abs=0.1) and xa.max() == pytest.approx(50.0 + 2e3 / f, abs=0.1)
    assert xb.max() == pytest.approx(1e3 * res.t_fine[-1]) and xb.min() == pytest.approx(xb.max() - 2e3 / f, abs=0.1)
    assert "THD window" in fa.axes[2].get_xlabel() and "50 ms" in fa.axes[2].get_xlabel()
    assert "last 2 cycles" in fb.axes[2].get_xlabel()
    # the legends sit right of the axes, not over the waveforms' peaks
    fa.canvas.draw()
    for ax in fa.axes:
        assert ax.get_legend().get_window_extent().x0 >= ax.get_window_extent().x1
    assert (tmp_path / "a.png").stat().st_size > 10_000 and np.all(np.isfinite(xa))
