"""The PIL link-time estimate: frame sizes from the protocol's layout, the wire time at 8N1, the
duration text and the line printed before a run."""
import pytest

from annmpc.codegen import porting as P
from annmpc.verify import pil

# the frame as documented (README "PIL", annmpc_pil_target.c): SOF | LEN u16 | SEQ | TYPE | payload | CRC u16
SOF, LEN, SEQ, TYPE, CRC = 1, 2, 1, 1, 2
OVERHEAD = SOF + LEN + SEQ + TYPE + CRC                       # 7
STEP_IN = 1 + 8 * 4                                           # index + 8 inputs (float32 / int32)
STEP_OUT_HEAD = 1 + 1 + 4 + 2                                 # index, decision, cycles u32, count u16
RESULT = 7 * 4                                                # annmpc_selftest_result: 7 x u32


def test_step_and_selftest_frame_sizes():
    assert STEP_IN == P.PIL_MAX_IN
    assert pil.step_bytes(7) == (OVERHEAD + STEP_IN, OVERHEAD + STEP_OUT_HEAD + 7 * 4) == (40, 43)
    assert pil.step_bytes(49) == (40, 7 + 8 + 49 * 4)          # horizon 2: 49 costs
    assert pil.selftest_bytes(5) == (OVERHEAD, OVERHEAD + 1 + 5 * RESULT) == (7, 148)


def test_link_estimate_is_bytes_times_10_over_baud():
    est = pil.link_estimate([(29_000, 40, 43)] * 5, 115200)
    assert est["exchanges"] == 145_000 and est["bytes"] == 145_000 * 83
    assert est["seconds"] == pytest.approx(145_000 * 83 * 10 / 115200)          # 1044.79 s
    mixed = pil.link_estimate([(100, 40, 43), (100, 40, 211), (0, 99, 99)], 9600)
    assert mixed["exchanges"] == 200 and mixed["request_bytes"] == [40] and mixed["reply_bytes"] == [43, 211]
    assert mixed["seconds"] == pytest.approx(100 * (83 + 251) * 10 / 9600)


@pytest.mark.parametrize("s,text", [
    (0.0, "0 ms"), (0.0137, "13 ms"), (4.29, "4.2 s"), (59.9, "59 s"), (60.0, "1 min 0 s"),
    (1044.79, "17 min 24 s"), (2 * 3600 + 14 * 60 + 59.9, "2 h 14 min"), (3 * 86400 + 5 * 3600 + 3599, "3 d 5 h"),
])
def test_duration_rounds_down(s, text):
    assert pil.duration(s) == text


def test_estimate_line_and_hint():
    long = pil.link_estimate([(29_000, 40, 43)] * 5, 115200)
    line = pil.estimate_line(long, "29,000 steps x 5 controllers", "fewer --cases")
    assert line.startswith("PIL link: 145,000 exchanges (29,000 steps x 5 controllers) of 40 B out + 43 B back "
                           "at 115200 baud")
    assert ">= 17 min 24 s" in line and "lower bound" in line and line.endswith("; to shorten it: fewer --cases")
    assert "\n" not in line
    short = pil.link_estimate([(1000, 40, 43), (1000, 40, 211)], 115200)
    line = pil.estimate_line(short, "1,000 steps x 2 controllers", "fewer --cases")
    assert "43-211 B back" in line and "shorten" not in line
    one = pil.estimate_line(pil.link_estimate([(1, 7, 148)], 115200), "SELFTEST", "a higher --baud")
    assert one.startswith("PIL link: 1 exchange (SELFTEST) of 7 B out + 148 B back") and ">= 13 ms" in one
