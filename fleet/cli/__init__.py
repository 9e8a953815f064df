"""``fleet``: run, reproduce and measure the fleet harness from the command line.

Exit codes: 0 the run(s) succeeded; 1 a run finished but failed its criteria (unsafe,
deadlocked or not arrived); 2 bad usage or configuration.
"""

from __future__ import annotations

import argparse
import sys

from bridge import options
from bridge.config import ConfigError
from bridge.process import setup_logging
from fleet.cli import configs, network, recording, run, studies, up
from fleet.cli.common import EXIT_FAILED_RUN, EXIT_OK, EXIT_USAGE

__all__ = ["EXIT_FAILED_RUN", "EXIT_OK", "EXIT_USAGE", "main"]

# each module adds its subcommands with register(sub) and gives each one a run(args) -> exit code
COMMANDS = (run, up, recording, studies, configs, network)


def parser() -> argparse.ArgumentParser:
    top = argparse.ArgumentParser(
        prog="fleet",
        description="Decentralised CBF collision avoidance inside thruster allocation: "
        "simulate the paper's scenarios, reproduce its figures and Table I, run a fleet of processes, "
        "record and replay it, benchmark the QP.",
        epilog="Exit codes: 0 success, 1 a run failed its criteria (unsafe, deadlock, not arrived), 2 usage error.",
        parents=[options.logging_options()],
    )
    sub = top.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module in COMMANDS:
        module.register(sub)
    return top


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    setup_logging(args.log_level, args.log_json)
    try:
        return args.run(args)
    except ConfigError as exc:
        print(f"fleet: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("fleet: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
