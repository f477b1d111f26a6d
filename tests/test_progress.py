"""Progress off a terminal: a plain line per interval, no tqdm redraws."""
import io
import subprocess
import sys

from annmpc import progress


def test_lines_print_once_per_interval():
    t = [0.0]
    out = io.StringIO()
    p = progress.Lines(1000, "sil", "step", interval=20.0, clock=lambda: t[0], out=out)
    for _ in range(10):               # 10 updates within the first interval: nothing
        t[0] += 1.0
        p.update(10)
    assert out.getvalue() == ""
    t[0] = 25.0
    p.set_postfix(val_acc="0.9900")
    p.update(150)
    t[0] = 30.0                       # 5 s after the last line: nothing new
    p.update(100)
    p.close()
    assert out.getvalue() == "sil: 250/1,000 steps (25 %), 25 s, val_acc 0.9900\n"


def test_bar_off_a_terminal_is_lines():
    code = "from annmpc import progress; print(type(progress.bar(5, 'x', 'step')).__name__)"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert r.stdout.strip() == "Lines" and "\r" not in r.stderr
