import math

import pytest

from annmpc.errors import ConfigError
from annmpc.physics.conditions import TEST_CASES, TRAINING, get_condition, parse_case_list
from annmpc.physics.loads import RL, Rectifier, Resistive, load_from_dict, load_to_dict
from annmpc.physics.params import SystemParams
from annmpc.physics.units import parse_si


@pytest.mark.parametrize("text,value", [("25u", 25e-6), ("2.5m", 2.5e-3), ("3k", 3e3), ("1e-3", 1e-3),
                                        ("10M", 10e6), ("10meg", 10e6), ("10MEG", 10e6), ("500", 500.0),
                                        ("-1", -1.0), ("-25u", -25e-6), ("5\u00b5", 5e-6), ("5\u03bc", 5e-6)])
def test_parse_si(text, value):
    assert parse_si(text) == pytest.approx(value, rel=1e-12)


@pytest.mark.parametrize("text,literal", [("30u", "30e-6"), ("33u", "33e-6"), ("2.2m", "2.2e-3"), ("0.1u", "0.1e-6"),
                                          ("1.5e2k", "1.5e5"), ("7n", "7e-9"), ("-40u", "-40e-6")])
def test_parse_si_is_the_float_of_the_literal(text, literal):
    """'30u' is the same float as 30e-6 (30 * 1e-6 is not: 2.9999999999999997e-05), so a plant
    typed with prefixes is the default plant, with the same cache key."""
    assert parse_si(text) == float(literal)


@pytest.mark.parametrize("text,unit,value", [
    ("40uF", "F", 40e-6), ("40 uF", "F", 40e-6), ("25us", "s", 25e-6), ("2s", "s", 2.0), ("2.5mH", "H", 2.5e-3),
    ("10kohm", "ohm", 10e3), ("10 kOhm", "ohm", 10e3), ("10k\u03a9", "ohm", 10e3), ("10k\u2126", "ohm", 10e3),
    ("10megohm", "ohm", 10e6), ("0.5kV", "V", 500.0), ("3mA", "A", 3e-3), ("50Hz", "Hz", 50.0), ("1kHz", "Hz", 1e3),
    ("25u", "s", 25e-6), ("3V2", "V^2", 3.0)])
def test_parse_si_takes_the_quantitys_own_unit(text, unit, value):
    assert parse_si(text, unit) == pytest.approx(value, rel=1e-12)


@pytest.mark.parametrize("text,unit", [("25x", "ohm"), ("1e-3x", "s"), ("40mH", "F"), ("25q", "s"),
                                       ("40uF", ""), ("2.5ms", "H"), ("10kohms", "ohm"), ("25 u x", "s"), ("5K", ""),
                                       ("nanF", "F"), ("1e", "")])
def test_parse_si_rejects_other_units_and_stray_letters(text, unit):
    with pytest.raises(ConfigError, match=rf"^params\.X: cannot read '{text}': .*SI prefix.*"
                                          + (f"the unit {unit}" if unit else "no unit")):
        parse_si(text, unit, "params.X")


def test_parse_si_rejects_garbage():
    with pytest.raises(ConfigError):
        parse_si("abc")
    assert math.isnan(parse_si("nan"))


@pytest.mark.parametrize("kw", [dict(L=-1), dict(Ts=0), dict(Ts=2e-3), dict(C=float("nan")), dict(Vdc=0),
                                dict(Vref=0.0), dict(Vref=-1.0), dict(Vref=400.0), dict(rotation="sideways"),
                                dict(L=2.0)])
def test_params_validation(kw):
    with pytest.raises(ConfigError):
        SystemParams(**kw)


def test_loads_validate_and_round_trip():
    for bad in (lambda: Resistive(0), lambda: Resistive(float("nan")), lambda: RL(10, -1e-3),
                lambda: Rectifier(60, 0)):
        with pytest.raises(ConfigError):
            bad()
    for ld in (Resistive(10.0), RL(100.0, 0.01), Rectifier(60.0, 300e-6)):
        assert load_from_dict(load_to_dict(ld)) == ld
    with pytest.raises(ConfigError):
        load_from_dict({"kind": "capacitive"})


def test_conditions_tables():
    assert len(TRAINING) == 70 and len(TEST_CASES) == 50
    t1, t61 = TRAINING["T1"], TRAINING["T61"]
    assert (t1.params.Ts, t1.params.L, t1.load.R) == (10e-6, 3.5e-3, 1.0)
    assert isinstance(t61.load, Rectifier) and t61.load.R_nl == 60 and t61.load.C_nl == pytest.approx(3e-3)
    assert TRAINING["T51"].t_end == 0.11
    s20 = get_condition("s20")
    assert s20.load.kind == "open" and s20.params.Vref == 250 and s20.paper_thd_mpc == 5.34
    s49 = get_condition("S49")
    assert s49.load.R_nl == 1e3 and s49.params.C == pytest.approx(35e-6)
    assert parse_case_list("S1-S3,S20") == ["S1", "S2", "S3", "S20"]
    with pytest.raises(ConfigError):
        get_condition("S51")


def test_cache_prune_drops_least_recently_used_entries_only(tmp_path, monkeypatch):
    import os

    from annmpc.fileio import cache_limit_bytes, prune_cache
    names = ["dataset70-a.npz", "dataset70-b.npz", "model70-c.json", "hardware-h1-d.json"]
    for t, name in enumerate(names, start=1):
        (tmp_path / name).write_bytes(b"x" * 100)
        os.utime(tmp_path / name, (t, t))                   # a is the least recently used
    (tmp_path / "notes.txt").write_bytes(b"y" * 1000)       # not annmpc's: never touched
    assert prune_cache(tmp_path, limit_bytes=0) == []        # 0: no limit
    gone = prune_cache(tmp_path, limit_bytes=250, keep=[tmp_path / "dataset70-a.npz"])
    assert [p.name for p in gone] == ["dataset70-b.npz"]     # a is kept although oldest
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dataset70-a.npz", "hardware-h1-d.json",
                                                          "model70-c.json", "notes.txt"]
    assert [p.name for p in prune_cache(tmp_path, limit_bytes=250)] == ["dataset70-a.npz"]
    monkeypatch.setenv("ANNMPC_CACHE_MB", "0.5")
    assert cache_limit_bytes() == 500_000
    monkeypatch.delenv("ANNMPC_CACHE_MB")
    assert cache_limit_bytes() == 1e9
    for bad in ("lots", "-1", "nan", "inf"):
        monkeypatch.setenv("ANNMPC_CACHE_MB", bad)
        with pytest.raises(ConfigError, match="ANNMPC_CACHE_MB"):
            cache_limit_bytes()
