"""Delay and loss in the simulator: reproducibility, the acceptance case, the scenario table,
and ``fleet sweep`` (its table, plot and envelope sentence)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from helpers import SHIPPED, short_scenario

from bridge.config import ConfigError
from bridge.impairment import ImpairmentConfig, parse_spec
from fleet import cli
from fleet.options import RunOptions
from fleet.results.metrics import summarize
from fleet.scenario import load_scenario
from fleet.sim import simulate
from fleet.studies.sweep import envelope_sentence, format_table, read_csv

RULES = (
    "peer:delay_s=0.3,jitter_s=0.1,jitter=normal,loss=0.2",
    "peer:2>*:burst=0.05/0.3",
    "to_hull:delay_s=0.1,loss=0.05",
    "from_hull:3:delay_s=0.2",
)


def _impaired(seed: int) -> ImpairmentConfig:
    return ImpairmentConfig(seed=seed, rules=tuple(parse_spec(r) for r in RULES))


@pytest.mark.slow
def test_same_seed_same_run_and_another_seed_another(tmp_path):
    sc = load_scenario(short_scenario(tmp_path, "crossing-milliampere", 80.0))
    a = simulate(sc, RunOptions(impairment=_impaired(5), delay_aware=True))
    b = simulate(sc, RunOptions(impairment=_impaired(5), delay_aware=True))
    assert np.array_equal(a.x, b.x) and np.array_equal(a.u, b.u) and a.link_counters == b.link_counters
    c = simulate(sc, RunOptions(impairment=_impaired(6), delay_aware=True))
    assert not np.array_equal(a.x, c.x) and a.link_counters != c.link_counters
    plain = simulate(sc)
    assert not np.array_equal(a.x, plain.x)  # the impairment did something
    assert a.link_counters["peer:2>1"]["lost_burst"] > 0 and a.link_counters["to_hull:1"]["lost"] > 0


@pytest.mark.slow
@pytest.mark.parametrize("name", ["crossing-milliampere", "crossing-drillship"])
def test_200_ms_and_20_percent_loss_the_delay_aware_barrier_keeps_the_distance(name):
    impairment = ImpairmentConfig(seed=1, rules=(parse_spec("peer:delay_s=0.2,loss=0.2"),))
    aware = summarize(simulate(load_scenario(name), RunOptions(impairment=impairment, delay_aware=True)))
    assert aware["min_distance_ratio"] >= 0.98 and aware["success"]
    assert aware["delay_aware"] and aware["impairment"]["specs"] == ["peer:delay_s=0.2,loss=0.2"]
    lost = sum(c["lost"] for c in aware["link_counters"].values())
    offered = sum(c["offered"] for k, c in aware["link_counters"].items() if k.startswith("peer:"))
    assert abs(lost / offered - 0.2) < 0.01  # 48 000 peer messages: 3.3 sigma is 0.006


def test_a_scenario_carries_its_impairment_and_the_command_line_adds_to_it(tmp_path, capsys):
    text = (SHIPPED / "crossing-drillship.toml").read_text().replace("duration_s = 400.0", "duration_s = 30.0")
    path = tmp_path / "impaired.toml"
    path.write_text(text + '\n[impairment]\nseed = 4\n[impairment.links]\n"peer" = { delay_s = 0.5 }\n')
    sc = load_scenario(path)
    assert sc.impairment.seed == 4 and sc.impairment.link("peer", 1, 2).delay_s == 0.5
    code = cli.main(["sim", str(path), "--impair", "peer:1>2:loss=0.5", "--delay-aware", "--json", "--quiet"])
    summary = json.loads(capsys.readouterr().out)
    assert code == 1 and not summary["arrived"]  # 30 s is too short to arrive: a failed run, exit 1
    assert summary["impairment"]["seed"] == 4 and summary["delay_aware"]
    assert summary["impairment"]["specs"] == ["peer:delay_s=0.5", "peer:1>2:loss=0.5"]
    assert summary["link_counters"]["peer:1>2"]["lost"] > 0 and summary["link_counters"]["peer:2>1"]["lost"] == 0
    bad = tmp_path / "bad.toml"
    bad.write_text(text + '\n[impairment.links]\n"peer" = { delay = 0.5 }\n')
    with pytest.raises(ConfigError, match=r"bad\.toml.*unknown key 'delay'"):
        load_scenario(bad)
    assert cli.main(["sim", str(path), "--impair", "peer:loss=3"]) == 2
    assert "probability" in capsys.readouterr().err


@pytest.mark.process
def test_fleet_sweep_writes_its_table_plot_and_envelope(tmp_path, capsys):
    out = tmp_path / "sweep"
    argv = ["sweep", "--vessel", "drillship", "--delays", "0,1", "--losses", "0,0.5", "--barrier", "plain"]
    code = cli.main([*argv, "--out", str(out)])
    printed = capsys.readouterr()
    assert code == 0
    rows = read_csv(out / "sweep.csv")
    assert len(rows) == 4 and {(r["delay_s"], r["loss"]) for r in rows} == {(0, 0), (0, 0.5), (1, 0), (1, 0.5)}
    assert (out / "sweep.png").stat().st_size > 10_000
    assert "[  4/4]" in printed.err  # progress, one line per run
    assert "drillship (crossing-drillship): the plain barrier kept >= 0.98 d_min" in printed.out
    assert 0.4 < next(r for r in rows if r["loss"] == 0.5)["measured_loss"] < 0.6


def test_the_envelope_names_where_safety_ends():
    def row(delay, loss, ratio, arrived=True):
        return {
            "vessel": "milliampere",
            "barrier": "plain",
            "delay_s": delay,
            "loss": loss,
            "min_distance_ratio": ratio,
            "safe": ratio >= 0.98,
            "arrived": arrived,
            "qp_fallbacks": 0,
            "max_arrival_time_s": 200.0 if arrived else None,
        }

    rows = [row(0, 0, 1.02), row(0, 0.5, 1.01), row(1, 0, 0.99), row(1, 0.5, 0.95), row(2, 0, 0.9, False)]
    sentence = envelope_sentence(rows, "milliampere")
    assert "kept >= 0.98 d_min up to 0 s at every loss rate and fell to 0.950 d_min at 1 s, 50%" in sentence
    assert "worst 0.900 at 2 s, 0%" in sentence and "1 of 5 points not every vessel arrived (from 2 s)" in sentence
    table = "\n".join(format_table(rows))
    assert "0.950!" in table and "0.900!*" in table
