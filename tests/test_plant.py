"""The simulated hull: one plant step for fleet sim and hull-sitl, thrust clamped, the fail-safe hold."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from helpers import short_scenario

from bridge.config import ConfigError
from fleet.scenario import load_scenario
from fleet.sim import simulate
from plant import hull as plant_hull
from plant.config import load_plant_config, plant_config_toml
from plant.hull import CommandHold, Hull
from vessel_models.loader import load_model


def test_fleet_sim_steps_its_vessels_through_the_plant_hull(tmp_path, monkeypatch):
    """Replaying the simulator's commands through fresh Hull objects with the SITL's own step
    (plant.hull.plant_step, plain Python) gives its trajectories bit for bit, and every
    vessel-period of the run went through plant.hull.Hull (with its compiled step)."""
    calls = []
    real_advance = plant_hull.Hull.advance

    def counting_advance(self):
        calls.append(self.period_step)
        return real_advance(self)

    monkeypatch.setattr(plant_hull.Hull, "advance", counting_advance)
    scenario = load_scenario(short_scenario(tmp_path, "crossing-milliampere", 20.0))
    result = simulate(scenario)
    steps, n = result.x.shape[0] - 1, len(scenario.vessels)
    assert len(calls) == steps * n  # 200 periods x 4 vessels
    assert all(step is not None for step in calls)  # the compiled period step
    monkeypatch.setattr(plant_hull.Hull, "advance", real_advance)
    for i, vid in enumerate(scenario.ids):
        cfg = scenario.plant_config(vid)
        hull = Hull(cfg.model(), cfg.start_state(), cfg.control_period_s, cfg.physics_step_s)
        for k in range(steps):
            assert hull.x == tuple(result.x[k, i])
            hull.apply(result.u[k, i])
            hull.advance()
        assert hull.x == tuple(result.x[steps, i])


def test_thrust_is_clamped_to_the_hull_limits_and_azimuths_pass():
    model = load_model("csad").model
    hull = Hull(model, np.zeros(6), 0.1, 0.05)
    lim = model.limits
    k = model.n_thrusters
    u = np.concatenate([np.full(k, 10 * lim.f_max_n), np.linspace(-3.0, 3.0, k)])
    u[0] = 10 * lim.f_min_n
    hull.apply(u)
    assert hull.applied[0] == lim.f_min_n and np.all(hull.applied[1:k] == lim.f_max_n)
    np.testing.assert_array_equal(hull.applied[k:], u[k:])
    clamped = Hull(model, np.zeros(6), 0.1, 0.05)
    clamped.apply(np.clip(u, [lim.f_min_n] * k + [-9] * k, [lim.f_max_n] * k + [9] * k))
    hull.advance()
    clamped.advance()
    assert hull.x == clamped.x  # the plant never integrates more thrust than the hull has


def test_command_hold_applies_the_newest_until_the_timeout_then_fails_safe():
    hold = CommandHold(timeout_s=0.5)
    assert hold.decide(0.0).command is None and hold.failsafe_ticks == 0  # nothing yet: not a fail-safe tick
    hold.offer("a", 0.0, 0.0)
    hold.offer("old", -0.1, -0.1)  # overtaken under reordering: not taken
    assert hold.decide(0.5).command == "a"  # 0.5 s old: still fresh (the timeout is inclusive)
    late = hold.decide(0.6)
    assert late.command is None and late.entered_failsafe and hold.failsafe_ticks == 1
    assert not hold.decide(0.7).entered_failsafe and hold.failsafe_ticks == 2
    hold.offer("b", 0.7, 0.7)
    back = hold.decide(0.8)
    assert back.command == "b" and back.left_failsafe and hold.failsafe_ticks == 2


def test_plant_config_round_trips_and_matches_the_scenario(tmp_path):
    scenario = load_scenario("crossing-drillship")
    cfg = scenario.plant_config(3)
    path = tmp_path / "hull-3.toml"
    path.write_text(plant_config_toml(cfg))
    assert load_plant_config(path) == cfg
    entry = scenario.entry(3)
    np.testing.assert_array_equal(cfg.start_state()[:2], [entry.start.north_m, entry.start.east_m])


def test_the_plant_model_is_its_own_object_and_can_differ(tmp_path):
    """Model mismatch is a setting: the simulated hulls integrate plant_vessel, the controllers plan with vessel."""
    scenario = load_scenario("crossing-milliampere")
    assert scenario.plant_model() is not scenario.spec().model
    heavy = tmp_path / "heavy.toml"
    heavy.write_text(Path(load_model("milliampere").source).read_text().replace("m11 = 2389.657", "m11 = 3000.0"))
    text = short_scenario(tmp_path, "crossing-milliampere", 10.0).read_text()
    mismatch = tmp_path / "mismatch.toml"
    mismatch.write_text(text.replace('vessel = "milliampere"', f'vessel = "milliampere"\nplant_vessel = "{heavy}"', 1))
    same = simulate(load_scenario(short_scenario(tmp_path, "crossing-milliampere", 10.0)))
    other = simulate(load_scenario(mismatch))
    assert load_scenario(mismatch).plant_config(1).vessel == str(heavy)
    assert np.all(np.isfinite(other.x)) and not np.array_equal(same.x, other.x)
    mismatch.write_text(
        text.replace('vessel = "milliampere"', 'vessel = "milliampere"\nplant_vessel = "nowhere.toml"', 1)
    )
    with pytest.raises(ConfigError, match=r"nowhere\.toml"):
        load_scenario(mismatch)


def _server(clock: str, **kwargs):
    from bridge.clock import parse_clock
    from plant.server import HullServer

    model = load_model("milliampere").model
    hull = Hull(model, np.zeros(6), 0.1, 0.05)
    return hull, HullServer(hull, parse_clock(clock), command_timeout_s=1.0, vessel_id=1, **kwargs)


def _command(t: float, thrust: float, lockstep: bool, armed: bool = True):
    from bridge import mavlink_profile as mp

    return mp.ThrusterCommand(t, np.array([thrust, thrust]), np.zeros(2), armed, lockstep)


def test_lockstep_server_steps_once_per_command_of_its_instant_and_repeats_for_a_stale_one():
    hull, server = _server("lockstep")
    assert server.on_command(_command(0.0, 200.0, True), now=0.0)  # step to t = 0.1, report
    assert hull.step == 1 and hull.applied[0] == 200.0
    assert server.on_command(_command(0.0, 200.0, True), now=0.0)  # a retry: report again, no step
    assert hull.step == 1 and server.counters.stale_commands == 1
    assert not server.on_command(_command(5.0, 200.0, True), now=0.0)  # not its instant: nothing
    assert hull.step == 1 and server.counters.commands == 3


def test_lockstep_server_fails_safe_when_the_link_delivers_nothing_fresh():
    from bridge.impairment import ImpairmentConfig, parse_spec

    # every command from 1 s on is lost: the newest delivered one ages past the 1 s timeout
    outage = ImpairmentConfig(seed=0, rules=(parse_spec("to_hull:outages=1-100"),))
    hull, server = _server("lockstep", impairment=outage)
    for _ in range(30):
        server.on_command(_command(hull.time_s, 300.0, True), now=0.0)
    # the outage window is closed: the last command delivered is that of t = 0.9 s, so from
    # t = 2.0 s (step 20) on the newest is over 1 s old: steps 20-29 fail safe
    assert server.hold.failsafe_ticks == 10 and hull.applied[0] == 0.0 and not hull.armed


def test_realtime_server_starts_on_the_first_armed_command_and_ticks_on_the_wall_clock():
    hull, server = _server("realtime:10")  # a period is 0.01 wall seconds
    server.on_command(_command(0.0, 100.0, False, armed=False), now=0.0)
    server.deliver(0.0)
    assert not server.started and not server.tick_due(1.0)  # disarmed: the clock has not started
    server.on_command(_command(0.0, 100.0, False), now=1.0)
    server.deliver(1.0)
    assert server.started and not server.tick_due(1.005)
    assert server.tick_due(1.010) and hull.step == 1 and hull.applied[0] == 100.0
    wall, stepped = 1.010, 1
    while stepped < 20:  # no command after the first: fresh for 1 s of simulation time (10 periods)
        wall += 0.01
        stepped += server.tick_due(wall + 1e-9)
    assert hull.step == 20 and server.hold.failsafe_ticks == 20 - 11 and hull.applied[0] == 0.0


def test_a_realtime_hull_waiting_for_its_start_waits_in_the_poll_instead_of_spinning():
    from plant.server import IDLE_WAIT_S

    _hull, server = _server("realtime:10")
    # long past the first period it would have had: still no armed command, so nothing is due
    assert server.poll_timeout(5.0) == pytest.approx(IDLE_WAIT_S) and not server.tick_due(5.0)
    server.on_command(_command(0.0, 100.0, False), now=5.0)
    server.deliver(5.0)
    assert server.poll_timeout(5.004) == pytest.approx(0.006)  # started: the next period is due at 5.01


def test_a_running_realtime_hull_on_a_plain_link_may_read_its_commands_at_its_ticks():
    from bridge.impairment import ImpairmentConfig, parse_spec

    assert not _server("lockstep")[1].reads_at_ticks()
    _hull, server = _server("realtime:10")
    assert not server.reads_at_ticks()  # the first armed command starts the clock when it arrives
    server.on_command(_command(0.0, 100.0, False), now=1.0)
    server.deliver(1.0)
    assert server.reads_at_ticks()
    delayed = ImpairmentConfig(seed=0, rules=(parse_spec("to_hull:delay_s=0.02"),))
    _hull, server = _server("realtime:10", impairment=delayed)
    server.on_command(_command(0.0, 100.0, False), now=1.0)
    server.deliver(1.03)
    assert server.started and not server.reads_at_ticks()  # each command is delayed from its arrival


def test_commands_read_at_the_tick_step_the_hull_as_commands_read_when_they_came():
    """What reads_at_ticks allows: the loop that sleeps to the tick and then reads what came
    applies the same commands as the loop that woke for each one (realtime:10, 0.01 s periods)."""
    arrivals = [(1.0, 0.0, 100.0), (1.003, 0.0, 120.0), (1.012, 0.1, 150.0), (1.025, 0.2, -80.0), (1.027, 0.2, 60.0)]
    ticks = [1.010, 1.020, 1.030, 1.040]
    eager_hull, eager = _server("realtime:10")
    lazy_hull, lazy = _server("realtime:10")
    eager.on_command(_command(0.0, 100.0, False), now=1.0)  # both started by the same first command
    eager.deliver(1.0)
    lazy.on_command(_command(0.0, 100.0, False), now=1.0)
    lazy.deliver(1.0)
    eager_applied, lazy_applied = [], []
    pending = list(arrivals[1:])
    for tick in ticks:
        came = [a for a in pending if a[0] <= tick]
        pending = [a for a in pending if a[0] > tick]
        for arrived, t, thrust in came:  # the eager loop: woken by each datagram
            eager.on_command(_command(t, thrust, False), now=arrived)
            eager.deliver(arrived)
        assert eager.tick_due(tick)
        eager_applied.append(eager_hull.applied.copy())
        assert lazy.reads_at_ticks()
        for _arrived, t, thrust in came:  # the lazy loop: everything that came, read at the tick
            lazy.on_command(_command(t, thrust, False), now=tick)
        lazy.deliver(tick)
        assert lazy.tick_due(tick)
        lazy_applied.append(lazy_hull.applied.copy())
    assert [a[0] for a in eager_applied] == [120.0, 150.0, 60.0, 60.0]
    np.testing.assert_array_equal(np.array(eager_applied), np.array(lazy_applied))
    np.testing.assert_array_equal(eager_hull.x, lazy_hull.x)


def test_a_realtime_hull_that_woke_late_steps_the_periods_it_missed_and_keeps_the_clock():
    """A process stopped for 0.5 wall s (SIGSTOP, a loaded machine) at realtime:10: the water
    did not wait. It steps the 50 periods at once, the last command for the 1 s command
    timeout and zero thrust after, and the next period is due where it was always due."""
    hull, server = _server("realtime:10")
    server.on_command(_command(0.0, 100.0, False), now=1.0)
    server.deliver(1.0)
    assert server.tick_due(1.010) and hull.step == 1
    assert server.tick_due(1.515) and hull.step == 51 and server.counters.late_periods == 49
    assert hull.applied[0] == 0.0 and server.hold.failsafe_ticks == 51 - 11
    assert server.next_tick == pytest.approx(1.520) and not server.tick_due(1.519) and server.tick_due(1.520 + 1e-9)


def test_a_hull_far_behind_the_clock_restarts_it_rather_than_block(caplog):
    from plant.server import CATCH_UP_LIMIT_S

    hull, server = _server("realtime:10")
    server.on_command(_command(0.0, 100.0, False), now=1.0)
    server.deliver(1.0)
    late = 1.01 + 2 * CATCH_UP_LIMIT_S / 10  # twice the limit behind (a wall second is 10 of the run)
    with caplog.at_level("WARNING", logger="plant.sitl"):
        assert server.tick_due(late) and hull.step == 1 and server.counters.late_periods == 0
    assert "not caught up" in caplog.text and server.next_tick == pytest.approx(late + 0.01)


def test_the_compiled_plant_step_is_the_python_one_to_the_bit():
    """plant.compiled.integrate (the simulator's) against plant.dynamics.integrate (the SITL's):
    random states, forces and external loads on both hulls, compared with ==."""
    from plant import compiled, dynamics

    rng = np.random.default_rng(7)
    for name in ("milliampere", "csad"):
        model = load_model(name).model
        for i in range(2000):
            x = tuple(float(v) for v in rng.normal(size=6) * (100.0, 100.0, 3.0, 2.0, 1.0, 0.3))
            tau = tuple(float(v) for v in rng.normal(size=3) * (500.0, 300.0, 800.0))
            ext = tuple(float(v) for v in rng.normal(size=2) * 50.0) if i % 2 else (0.0, 0.0)
            expected = dynamics.integrate(model, x, tau, 0.1, 0.05, ext)
            assert compiled.integrate(model, x, tau, 0.1, 0.05, ext) == expected
    with pytest.raises(ValueError, match="does not divide"):
        compiled.integrate(model, (0.0,) * 6, (0.0, 0.0, 0.0), 0.1, 0.03)


@pytest.mark.parametrize("vessel", ["milliampere", "csad"])
def test_the_compiled_period_step_is_the_python_one_to_the_bit(vessel):
    """plant.compiled.period_step (b(u) and RK4 in one call, the simulator's hulls) against
    plant.hull.plant_step with numpy's b(u) and the plain-Python RK4 (the hull SITL's)."""
    from plant import compiled
    from plant.hull import plant_step

    assert compiled.AVAILABLE
    model = load_model(vessel).model
    k, lim = model.n_thrusters, model.limits
    rng = np.random.default_rng(11)
    for i in range(1000):
        x = tuple(float(v) for v in rng.normal(size=6) * (100.0, 100.0, 3.0, 2.0, 1.0, 0.3))
        f = rng.uniform(lim.f_min_n, lim.f_max_n, k) * 10.0 ** rng.uniform(-4, 0, k)
        u = np.concatenate((f, rng.uniform(-4 * np.pi, 4 * np.pi, k)))
        ext = tuple(float(v) for v in rng.normal(size=2) * 50.0) if i % 2 else (0.0, 0.0)
        assert compiled.period_step(model, x, u, 0.1, 0.05, ext) == plant_step(model, x, u, 0.1, 0.05, ext)


@pytest.mark.parametrize("vessel", ["milliampere", "csad"])
def test_the_compiled_thrust_map_is_numpys_to_the_bit(vessel):
    """plant.compiled.thrust_map calls the BLAS routine numpy's own product uses, so fleet sim's b(u)
    is the hull SITL's (vessel_models.model.thrust_map) bit for bit, not merely close."""
    from plant import compiled
    from vehicle_agent.vessel_spec import load_vessel
    from vessel_models.model import thrust_map

    assert compiled.AVAILABLE, "numpy's bundled BLAS was not found: fleet sim falls back to numpy's b(u)"
    model = load_vessel(vessel).model
    k, lim = model.n_thrusters, model.limits
    rng = np.random.default_rng(7)
    for _ in range(2000):
        f = rng.uniform(lim.f_min_n, lim.f_max_n, k) * 10.0 ** rng.uniform(-4, 0, k)
        u = np.concatenate((f, rng.uniform(-4 * np.pi, 4 * np.pi, k)))
        assert np.array_equal(compiled.thrust_map(model, u), thrust_map(model, u)), u
