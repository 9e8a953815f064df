"""One vessel's side of the harness.

``vehicle_agent.core`` is the pure control stack of the paper (models, PID, barrier
functions, allocation QP): no I/O, no clocks, no transport. ``vehicle_agent.vessel_spec`` holds
the vessel data files. The agent process that wraps the core comes with the fleet of
processes.
"""
