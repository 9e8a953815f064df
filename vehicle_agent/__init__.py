"""One vessel's controller, and the agent that runs it.

``core``          the pure control stack of the paper: reference filter and PID, barrier rows,
                  allocation QP (no I/O, no clocks, no transport)
``vessel_spec``   a vessel as the controller sees it: the model plus its Table II tuning
``peers``         what the vessel believes of its neighbours
``node``          the agent as an object: peer samples and own states in, commands out
``agent``         the ``vehicle-agent`` process: Zenoh and MAVLink wired to the node
``agent_config``  the agent's TOML file
"""
