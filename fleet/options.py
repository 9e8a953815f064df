"""A run's options, resolved once: the scenario with every switch of the command line applied.

    Scenario file  +  RunOptions (what the CLI changes; None = "the scenario's")
            \\              /
             resolve()  ->  ResolvedRun (frozen; no None left)
                               |-> controller_config(id)  fleet sim, one per vessel
                               |-> agent_config(id, fleet) fleet up, one TOML per agent
                               `-> plant_config(id)        fleet up, one TOML per hull-sitl

Every "None means the scenario's value" is decided here and nowhere else, so the simulator,
the launcher and each agent see the same run.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from bridge.impairment import ImpairmentConfig
from fleet.scenario import Environment, Scenario, goal_pose
from plant.config import PlantConfig
from vehicle_agent.agent_config import AgentConfig, GoalPose, SilentWindow
from vehicle_agent.core.allocation import Algorithm
from vehicle_agent.core.barrier import BarrierParams, RowVariant
from vehicle_agent.core.controller import ControllerConfig
from vehicle_agent.core.deadlock import DeadlockResolution
from vehicle_agent.peers import PEER_TIMEOUT_S
from vehicle_agent.vessel_spec import VesselSpec


@dataclass(frozen=True)
class RunOptions:
    """What a run changes relative to the scenario file (the CLI's switches)."""

    algorithm: Algorithm | None = None  # None: the scenario's
    uncontrolled: tuple[int, ...] = ()  # ids that solve without barrier rows
    cbf: bool = True  # False: no barrier rows for anyone
    deadlock_resolution: bool | None = None  # None: the scenario's setting
    external_force_ned_n: tuple[float, float] | None = None  # None: the scenario's environment
    wire: bool = False  # round states and commands exactly as the MAVLink wire does (float32)
    barrier_rows: RowVariant | None = None  # None: the scenario's
    impairment: ImpairmentConfig | None = None  # None: the scenario's
    delay_aware: bool | None = None  # None: the scenario's
    # end the run early once nothing left can change its judgement (fleet.sim.simulator.Settling)
    until_settled: bool = False


@dataclass(frozen=True, eq=False)
class ResolvedRun:
    """A scenario and its options with every choice made."""

    scenario: Scenario  # with the uncontrolled vessels and the environment of the options
    spec: VesselSpec  # the vessel the controllers plan with
    algorithm: Algorithm
    barrier_rows: RowVariant
    barrier: BarrierParams
    deadlock: DeadlockResolution
    delay_aware: bool
    impairment: ImpairmentConfig
    cbf: bool
    wire: bool
    until_settled: bool = False
    avoiding: dict[int, bool] = field(default_factory=dict)  # id: runs the barrier (controlled, CBF on)

    @property
    def ids(self) -> tuple[int, ...]:
        return self.scenario.ids

    def cooperative_peers(self, vessel_id: int) -> tuple[int, ...]:
        """The peers of ``vessel_id`` that run the same avoidance (shared rows split only with those)."""
        return tuple(v for v in self.ids if v != vessel_id and self.avoiding[v])

    def controller_config(self, vessel_id: int) -> ControllerConfig:
        """The controller of ``vessel_id``: the one its agent builds from :meth:`agent_config`, by the same code."""
        config = self.agent_config(vessel_id, fleet="sim").controller_config(self.spec)
        return replace(config, age_cap_s=PEER_TIMEOUT_S)  # the agent's --peer-timeout default

    def agent_config(self, vessel_id: int, fleet: str) -> AgentConfig:
        """What the agent of ``vessel_id`` is told (its controller equals :meth:`controller_config`)."""
        sc = self.scenario
        entry = sc.entry(vessel_id)
        goal = goal_pose(entry)
        # the scenario's own degrees, so the agent's radians() is bit-identical to the simulator's
        yaw_deg = entry.goal.yaw_deg if entry.goal.yaw_deg is not None else (entry.start.yaw_deg or 0.0)
        return AgentConfig(
            vessel=sc.vessel,
            id=vessel_id,
            fleet=fleet,
            peers=tuple(v for v in sc.ids if v != vessel_id),
            goal=GoalPose(north_m=float(goal[0]), east_m=float(goal[1]), yaw_deg=yaw_deg),
            barrier=self.barrier,
            algorithm=self.algorithm,
            use_barrier=self.avoiding[vessel_id],
            control_period_s=sc.control_period_s,
            duration_s=sc.duration_s,
            deadlock=self.deadlock,
            barrier_rows=self.barrier_rows,
            cooperative_peers=self.cooperative_peers(vessel_id),
            delay_aware=self.delay_aware,
            staleness_accel_m_s2=sc.staleness_accel_m_s2,
            load_reserve_fraction=sc.load_reserve_fraction,
            silence=sc.silence,
            silent=tuple(
                SilentWindow(f.from_s, f.to_s, f.behaviour)
                for f in sc.faults
                if f.kind == "silence" and f.vessel == vessel_id
            ),
        )

    def plant_config(self, vessel_id: int) -> PlantConfig:
        return self.scenario.plant_config(vessel_id)

    def goals(self) -> np.ndarray:
        return np.array([goal_pose(e) for e in self.scenario.vessels])


def resolve(scenario: Scenario, options: RunOptions | None = None) -> ResolvedRun:
    """Apply ``options`` to ``scenario``: the one place where an unset option takes the scenario's value."""
    options = options or RunOptions()
    if options.uncontrolled:
        scenario = scenario.with_uncontrolled(tuple(options.uncontrolled))
    if options.external_force_ned_n is not None:
        north, east = options.external_force_ned_n
        scenario = replace(scenario, environment=Environment(force_north_n=north, force_east_n=east))
    spec = scenario.spec()
    dl = scenario.deadlock_resolution
    enabled = dl.enabled if options.deadlock_resolution is None else options.deadlock_resolution
    return ResolvedRun(
        scenario=scenario,
        spec=spec,
        algorithm=Algorithm(options.algorithm or scenario.algorithm),
        barrier_rows=RowVariant(options.barrier_rows or scenario.barrier_rows),
        barrier=scenario.barrier_params(spec),
        deadlock=replace(dl, enabled=enabled),
        delay_aware=scenario.delay_aware if options.delay_aware is None else options.delay_aware,
        impairment=scenario.impairment if options.impairment is None else options.impairment,
        cbf=options.cbf,
        wire=options.wire,
        until_settled=options.until_settled,
        avoiding={v.id: options.cbf and v.controlled for v in scenario.vessels},
    )
