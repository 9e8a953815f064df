"""Scenario and vessel files: strict typed loading with errors that name the key and the file."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from bridge.config import ConfigError
from fleet.scenario import load_scenario, shipped_scenarios
from vehicle_agent.vessel_spec import load_vessel

SHIPPED = Path(__file__).resolve().parents[1] / "fleet" / "scenarios"


def test_shipped_scenarios_load_and_are_listed():
    names = shipped_scenarios()
    assert {"crossing-milliampere", "crossing-drillship"} <= set(names)
    for name in names:
        sc = load_scenario(name)
        assert 2 <= len(sc.vessels) <= 8 and sc.spec().model.n_thrusters in (2, 6)
        if name.startswith("crossing-") and not name.startswith("crossing-90"):
            assert len(sc.vessels) == 4


def test_crossing_geometry_is_corner_to_opposite_corner_heading_for_the_centre():
    import math

    for name, half in (("crossing-milliampere", 50.0), ("crossing-drillship", 10.0)):
        sc = load_scenario(name)
        for v in sc.vessels:
            assert abs(v.start.north_m) == half and abs(v.start.east_m) == half
            assert (v.goal.north_m, v.goal.east_m) == (-v.start.north_m, -v.start.east_m)
            heading = math.degrees(math.atan2(-v.start.east_m, -v.start.north_m))
            assert v.start.yaw_deg == pytest.approx(heading)


def _write(tmp_path, text: str) -> Path:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    return path


def _base_text() -> str:
    return (SHIPPED / "crossing-milliampere.toml").read_text()


def test_unknown_top_level_key_names_key_and_file(tmp_path):
    path = _write(tmp_path, _base_text().replace("duration_s = 400.0", "duration_s = 400.0\ndurration = 3"))
    with pytest.raises(ConfigError) as err:
        load_scenario(path)
    text = str(err.value)
    assert "durration" in text and str(path) in text and "did you mean 'duration_s'" in text


def test_unknown_nested_key_names_the_table(tmp_path):
    path = _write(tmp_path, _base_text().replace("rest_speed_m_s = 0.02", "rest_speed_m_s = 0.02\nrest_sped = 1.0"))
    with pytest.raises(ConfigError, match=r"bad\.toml\.evaluation: unknown key 'rest_sped'"):
        load_scenario(path)


def test_unknown_key_in_an_array_of_tables(tmp_path):
    path = _write(
        tmp_path,
        _base_text().replace(
            "goal = { north_m = 50.0, east_m = 50.0 }", "goal = { north_m = 50.0, east_m = 50.0, heigth = 1 }", 1
        ),
    )
    with pytest.raises(ConfigError, match=r"vessels\[0\]\.goal: unknown key 'heigth'"):
        load_scenario(path)


@pytest.mark.parametrize(
    ("old", "new", "message"),
    [
        ("duration_s = 400.0", 'duration_s = "long"', "duration_s: expected a number"),
        ("duration_s = 400.0", "duration_s = nan", "duration_s: expected a finite number"),
        ('vessel = "milliampere"', 'vessel = "titanic"', "unknown vessel 'titanic'"),
        ('algorithm = "modified"', 'algorithm = "clever"', "algorithm: 'clever' is not one of basic, modified"),
        ('algorithm = "modified"', 'barrier_rows = "half"', "barrier_rows: 'half' is not one of paper, shared"),
        ("id = 2", "id = 1", "vessel ids must be unique"),
        ("physics_step_s = 0.05", "physics_step_s = 0.03", "must divide control_period_s"),
    ],
)
def test_bad_values_fail_clearly(tmp_path, old, new, message):
    path = _write(tmp_path, _base_text().replace(old, new, 1))
    with pytest.raises(ConfigError, match=message):
        load_scenario(path)


def test_missing_required_key(tmp_path):
    path = _write(tmp_path, _base_text().replace('vessel = "milliampere"\n', ""))
    with pytest.raises(ConfigError, match="missing required key 'vessel'"):
        load_scenario(path)


def test_broken_toml_and_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_scenario(_write(tmp_path, "name = [unclosed"))
    with pytest.raises(ConfigError, match="no such file"):
        load_scenario(tmp_path / "absent.toml")
    with pytest.raises(ConfigError, match="unknown scenario 'nowhere'"):
        load_scenario("nowhere")


def test_vessel_file_with_a_typo_is_rejected(tmp_path):
    text = (Path(__file__).resolve().parents[1] / "vessel_models" / "data" / "csad.toml").read_text()
    path = tmp_path / "boat.toml"
    path.write_text(text.replace("X_uuu = -8.557", "X_uuuu = -8.557"))
    with pytest.raises(ConfigError, match=r"boat\.toml\.damping: unknown key 'X_uuuu'"):
        load_vessel(path)


@pytest.mark.process
def test_cli_reports_a_bad_scenario_with_exit_code_2(tmp_path):
    path = _write(tmp_path, _base_text().replace("square_side_m", "square_size_m"))
    proc = subprocess.run(
        [sys.executable, "-m", "fleet.cli", "sim", str(path), "--quiet"], capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 2
    assert "unknown key 'square_size_m'" in proc.stderr and "Traceback" not in proc.stderr


@pytest.mark.process
def test_cli_rejects_an_unknown_uncontrolled_id():
    proc = subprocess.run(
        [sys.executable, "-m", "fleet.cli", "sim", "crossing-drillship", "--uncontrolled", "9", "--quiet"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2 and "no vessel with id [9]" in proc.stderr


@pytest.mark.parametrize("delay_aware", [False, True])
def test_agent_and_plant_configs_round_trip_through_their_toml(tmp_path, delay_aware):
    """What fleet up writes for each agent and hull loads back equal, for every vessel of a scenario."""
    from dataclasses import replace

    from fleet.options import RunOptions, resolve
    from plant.config import load_plant_config, plant_config_toml
    from vehicle_agent.agent_config import agent_config_toml, load_agent_config

    scenario = replace(load_scenario("crossing-drillship"), staleness_accel_m_s2=0.05 if delay_aware else None)
    run = resolve(scenario, RunOptions(delay_aware=delay_aware, uncontrolled=(3,)))
    for vid in scenario.ids:
        agent, plant = run.agent_config(vid, "rt"), run.plant_config(vid)
        (tmp_path / "a.toml").write_text(agent_config_toml(agent))
        (tmp_path / "p.toml").write_text(plant_config_toml(plant))
        assert load_agent_config(tmp_path / "a.toml") == agent
        assert load_plant_config(tmp_path / "p.toml") == plant
        assert agent.use_barrier == (vid != 3) and 3 not in agent.cooperative_peers
