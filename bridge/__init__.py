"""The lowest floor: wire formats, transports and what every process shares. Knows nothing of control.

``mavlink_profile``  MAVLink 2 messages between a vessel's agent and its hull
``mavlink_input``    the counting MAVLink reader (one verdict per datagram)
``vessel_state``     the VesselState payload vessels publish over Zenoh
``diagnostics``      the diagnostics record agents publish: encoder, decoder, JSON Schema
``zenoh_bus``        the Zenoh key space and session configurations
``zenoh_auth``       Zenoh users and access control; ``signing`` MAVLink 2 signing keys
``impairment``       link delay, jitter, loss, bursts, reordering and outages
``clock``            the lockstep and realtime clocks
``config``           strict TOML -> dataclass loading, for every configuration file
``options``          the command-line option groups several processes share
``arguments``        argparse types that refuse NaN, inf and out-of-range values
``process``          shutdown on signals, exit with the parent, logging
"""
