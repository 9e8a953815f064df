"""Tick phases: each hull of a realtime fleet has its control instants at t_k = k T + phase."""

import math

import numpy as np
import pytest

from bridge.clock import parse_clock, phase_fits, step_of
from fleet.launch.launcher import on_grid, tick_phases
from fleet.scenario import load_scenario
from plant.config import PlantConfig, Resume, StartPose, load_plant_config, plant_config_toml
from plant.hull import Hull
from plant.sitl import hull_state, resume
from vessel_models.loader import load_model


def _hull(phase_s=0.0):
    return Hull(load_model("milliampere").model, np.zeros(6), 0.1, 0.05, phase_s=phase_s)


def test_the_phases_spread_over_the_whole_period_in_whole_microseconds():
    phases = tick_phases((3, 1, 7, 2), 0.1)
    assert list(phases) == [3, 1, 7, 2]
    assert list(phases.values()) == [0.0, 0.025, 0.05, 0.075]
    assert all(round(p * 1e6) == p * 1e6 for p in tick_phases(tuple(range(1, 17)), 0.1).values())
    assert max(tick_phases(tuple(range(1, 33)), 0.1).values()) == pytest.approx(0.096875)
    assert all(phase_fits(p, 0.1) for p in tick_phases(tuple(range(1, 1001)), 0.1).values())
    assert set(tick_phases((1, 2, 3), 0.1, spread=False).values()) == {0.0}


@pytest.mark.parametrize("T", [0.1, 0.05, 0.2, 1.0 / 3.0])
def test_a_stamp_names_its_instants_step_at_any_phase_within_the_period(T):
    # a stamp k T + phase is step k for every phase in [0, T), also when k T lands a few ulps
    # short (as a sum of periods does); the phases fleet up hands out are all in that range
    for k in (0, 1, 7, 599, 10_000, 123_456):
        for phase in (0.0, 1e-6, 0.3 * T, 0.5 * T, 0.75 * T, T * (1 - 3e-6)):
            assert step_of(k * T + phase, T) == k, (k, phase)
        assert step_of(math.fsum([T] * k) if k < 1000 else k * T, T) == k
        assert step_of(np.nextafter(k * T, -1.0), T) == k  # one ulp short of the instant
    assert step_of(0.7375, 0.1) == 7 and step_of(0.0375, 0.1) == 0
    assert not phase_fits(0.1, 0.1) and not phase_fits(-1e-9, 0.1) and not phase_fits(math.nan, 0.1)


def test_a_hull_with_a_phase_stamps_every_instant_with_it_and_steps_the_same():
    plain, shifted = _hull(), _hull(0.0375)
    assert hull_state(shifted).sim_time_s == 0.0375  # its t_0: the agent starts that much after the fleet
    for hull in (plain, shifted):
        hull.apply(np.array([100.0, 100.0, 0.3, -0.2]))
        for _ in range(7):
            hull.advance()
    assert shifted.x == plain.x  # the physics does not depend on where the clock's origin is
    assert shifted.time_s == pytest.approx(0.7375) and step_of(shifted.time_s, 0.1) == 7
    late = _hull(0.0875)  # a phase past half the period: its stamps still name their own steps
    for _ in range(7):
        late.advance()
    assert late.time_s == pytest.approx(0.7875) and step_of(late.time_s, 0.1) == 7


def test_the_plant_config_carries_the_phase_and_refuses_one_outside_the_period(tmp_path):
    cfg = PlantConfig("milliampere", 2, StartPose(1.0, 2.0), phase_s=0.025)
    path = tmp_path / "hull.toml"
    path.write_text(plant_config_toml(cfg))
    assert load_plant_config(path).phase_s == 0.025
    assert load_scenario("crossing-milliampere").plant_config(1).phase_s == 0.0
    assert PlantConfig("milliampere", 2, StartPose(1.0, 2.0), phase_s=0.096875).phase_s == 0.096875
    for bad in (-0.01, 0.1, 0.2, math.nan):
        with pytest.raises(ValueError, match="phase_s"):
            PlantConfig("milliampere", 2, StartPose(1.0, 2.0), phase_s=bad)


def test_a_resumed_hull_with_a_phase_keeps_it_on_the_fleet_clock():
    # instants at t_k = k T + 0.03 s, last seen at t = 60.03 s, fleet started at unix 1000 at 4x:
    # at unix 1017.01 (t = 68.04 s) the present period is step 680 (t = 68.03 s), and the next
    # one ends at t = 68.13 s, unix 1000 + 68.13 / 4 = 1017.0325: 22.5 ms after now
    state = Resume(60.03, (10.0, 20.0, 0.5, 1.0, 0.0, 0.0), fleet_start_unix=1000.0, command=(150.0, 150.0, 0.2, 0.2))
    hull = _hull(0.03)
    next_tick = resume(hull, state, parse_clock("realtime:4"), now_unix=1017.01, now_mono=500.0)
    assert hull.step == 680 and hull.time_s == pytest.approx(68.03)
    assert next_tick == pytest.approx(500.0225)
    # a phase past half the period: last seen at t = 60.08 s (step 600), and at t = 68.04 s the
    # present period is step 679 (t = 67.98 s), whose successor is due at unix 1017.02
    state = Resume(60.08, (10.0, 20.0, 0.5, 1.0, 0.0, 0.0), fleet_start_unix=1000.0, command=(150.0, 150.0, 0.2, 0.2))
    hull = _hull(0.08)
    next_tick = resume(hull, state, parse_clock("realtime:4"), now_unix=1017.01, now_mono=500.0)
    assert hull.step == 679 and hull.time_s == pytest.approx(67.98)
    assert next_tick == pytest.approx(500.01)


def test_states_sampled_with_a_phase_are_carried_to_the_common_instants():
    T, phase = 0.1, 0.025
    t = np.arange(50) * T
    truth = lambda s: np.column_stack(  # noqa: E731
        [3.0 * s, 1.0 - 0.5 * s, (np.pi - 0.2 + 0.4 * s + np.pi) % (2 * np.pi) - np.pi, 0 * s + 3.0, 0 * s, 0 * s]
    )
    sampled = truth(t + phase)
    grid = on_grid(sampled, phase, T)
    # linear motion comes back exactly, the yaw across +-pi too
    np.testing.assert_allclose(grid[1:, [0, 1, 3]], truth(t)[1:, [0, 1, 3]], atol=1e-12)
    yaw_error = (grid[1:, 2] - truth(t)[1:, 2] + np.pi) % (2 * np.pi) - np.pi
    assert np.max(np.abs(yaw_error)) < 1e-12 and np.all(np.abs(grid[:, 2]) <= np.pi)
    assert np.array_equal(grid[0], sampled[0])  # t_0: every hull holds its start state until its first command
    assert on_grid(sampled, 0.0, T) is sampled


def test_the_replay_takes_the_smallest_distance_across_vessels_of_different_phases():
    from pathlib import Path

    from recordings.replay import Recording, Track, min_distance_series

    def track(stamps, north):
        stamps = np.asarray(stamps, dtype=float)
        ne = np.column_stack([north(stamps), np.zeros_like(stamps)])
        empty = np.zeros((0, 6))
        return Track(stamps, ne, np.zeros(0), empty, empty, empty[:, :3], np.zeros(0), np.zeros(0), {}, {})

    k = np.arange(20)
    a = track(k * 0.1, lambda t: 2.0 * t)  # phase 0, 2 m/s north
    b = track(k * 0.1 + 0.025, lambda t: 30.0 - 3.0 * t)  # phase 25 ms, 3 m/s south
    rec = Recording(Path("x.mcap"), {}, {}, {1: a, 2: b}, 0, 10.0)
    t, d = min_distance_series(rec)
    # the first vessel's stamps from the second's first sample on, the second carried to them
    np.testing.assert_allclose(t, k[1:] * 0.1, atol=1e-9)
    np.testing.assert_allclose(d, np.abs(30.0 - 5.0 * t), atol=1e-9)
    # a gap of more than 1.5 periods in one vessel's states is not bridged
    gappy = track(np.delete(k, [8, 9, 10]) * 0.1 + 0.025, lambda t: 30.0 - 3.0 * t)
    t_gap, _ = min_distance_series(Recording(Path("x.mcap"), {}, {}, {1: a, 2: gappy}, 0, 10.0))
    assert 0.9 in np.round(t, 6) and not np.any(np.isclose(t_gap, 0.9)) and np.any(np.isclose(t_gap, 1.2))


def test_the_live_separation_joins_the_states_of_one_step_across_phases():
    import json

    from recordings.foxglove import FoxgloveChannels
    from recordings.replay import VesselGeometry, period_from_metadata

    geo = VesselGeometry(length_m=5.0, beam_m=2.8, thrusters_xy_m=[[-1.8, 0.0], [1.8, 0.0]], f_max_n=500.0,
                         d_min_m=10.0, goal=[50.0, 0.0, 0.0])  # fmt: skip
    ch = FoxgloveChannels({1: geo, 2: geo}, 10.0, period_s=period_from_metadata({"control_period_s": "0.1"}))
    state = lambda vid, t, north, v_north: {  # noqa: E731
        "id": vid, "seq": 0, "stamp_s": t, "north_m": north, "east_m": 0.0, "v_north_m_s": v_north, "v_east_m_s": 0.0
    }  # fmt: skip
    assert [m.topic for m in ch.on_state(1, state(1, 1.0, 10.0, 2.0), 0)] == ["foxglove/vessel/1/location"]
    out = ch.on_state(2, state(2, 1.0375, 30.0, -4.0), 0)  # the same step, 37.5 ms later on its hull's clock
    sep = json.loads(out[-1].data)
    # vessel 2 was at 30.15 m at t = 1.0: 20.15 m from vessel 1
    assert sep["t_s"] == pytest.approx(1.0) and sep["min_distance_m"] == pytest.approx(20.15, abs=1e-9)
    ch.on_state(1, state(1, 1.1, 10.2, 2.0), 0)
    sep = json.loads(ch.on_state(2, state(2, 1.1875, 29.5, -4.0), 0)[-1].data)  # 87.5 ms into the period
    # vessel 2 was at 29.85 m at t = 1.1: 19.65 m from vessel 1
    assert sep["t_s"] == pytest.approx(1.1) and sep["min_distance_m"] == pytest.approx(19.65, abs=1e-9)
    assert period_from_metadata({}) is None and period_from_metadata({"control_period_s": "nan"}) is None
