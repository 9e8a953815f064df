"""The top floor: scenarios and the ways to run them.

scenario.py, scenarios/   the scenario format and the shipped scenarios
options.py                a run's options, resolved once for every vessel
sim/                      one scenario in-process (fleet sim)
results/                  judging and writing a run (summary, files, figures)
launch/                   a fleet of processes (fleet up, the router, recording metadata)
studies/                  many runs: the paper, encounters, evaluate, sweep, benchmarks
cli/                      the fleet command
"""
