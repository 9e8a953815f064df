"""fleet scenarios, agent-config, plant-config and encounter: what a run is made of, printed."""

from __future__ import annotations

import argparse

from bridge import arguments
from bridge.config import ConfigError
from fleet.cli.common import EXIT_OK
from vehicle_agent.core.allocation import Algorithm


def register(sub) -> None:
    scenarios = sub.add_parser("scenarios", help="list the shipped scenarios")
    scenarios.set_defaults(run=run_scenarios)

    agent_cfg = sub.add_parser(
        "agent-config",
        help="print the agent TOML for one vessel of a scenario",
        description="What 'fleet up' writes for each agent; use it to start agents by hand.",
    )
    agent_cfg.add_argument("scenario")
    agent_cfg.add_argument("--id", type=arguments.vessel_id, required=True)
    agent_cfg.add_argument("--fleet", default="up")
    agent_cfg.add_argument("--algorithm", choices=[a.value for a in Algorithm])
    agent_cfg.add_argument(
        "--delay-aware", action="store_true", default=None, help="the delay-aware barrier (default: the scenario's)"
    )
    agent_cfg.set_defaults(run=run_agent_config)

    plant_cfg = sub.add_parser(
        "plant-config",
        help="print the hull SITL TOML for one vessel of a scenario",
        description="What 'fleet up' writes for each hull-sitl; use it to start hulls by hand.",
    )
    plant_cfg.add_argument("scenario")
    plant_cfg.add_argument("--id", type=arguments.vessel_id, required=True)
    plant_cfg.set_defaults(run=run_plant_config)

    enc = sub.add_parser(
        "encounter",
        help="print a seeded random encounter as a scenario file",
        description="The random encounters fleet evaluate runs: N vessels, starts and goals drawn in an area "
        "(at least 2 d_min apart, each travelling at least 40 m at milliAmpere scale), each heading for its goal.",
    )
    enc.add_argument("--vessel", choices=["milliampere", "drillship"], default="milliampere")
    enc.add_argument("--vessels", type=arguments.int_in(2, 64), default=6, metavar="N")
    enc.add_argument("--seed", type=arguments.seed, default=1)
    enc.set_defaults(run=run_encounter)


def run_scenarios(args: argparse.Namespace) -> int:
    from fleet.scenario import load_scenario, shipped_scenarios

    for name in shipped_scenarios():
        sc = load_scenario(name)
        print(f"{name:28s} {sc.vessel:12s} {len(sc.vessels)} vessels, {sc.duration_s:g} s  {sc.description}")
    return EXIT_OK


def run_agent_config(args: argparse.Namespace) -> int:
    from fleet.options import RunOptions, resolve
    from fleet.scenario import load_scenario
    from vehicle_agent.agent_config import agent_config_toml

    options = RunOptions(algorithm=args.algorithm, delay_aware=args.delay_aware)
    run = resolve(load_scenario(args.scenario), options)
    print(agent_config_toml(run.agent_config(args.id, args.fleet)), end="")
    return EXIT_OK


def run_plant_config(args: argparse.Namespace) -> int:
    from fleet.scenario import load_scenario
    from plant.config import plant_config_toml

    print(plant_config_toml(load_scenario(args.scenario).plant_config(args.id)), end="")
    return EXIT_OK


def run_encounter(args: argparse.Namespace) -> int:
    from fleet.studies.encounters import random_encounter

    try:
        print(random_encounter(args.vessel, args.vessels, args.seed)[1], end="")
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    return EXIT_OK
