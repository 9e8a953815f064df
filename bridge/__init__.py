"""Wire formats and transports. Knows nothing of control.

``mavlink_profile``  MAVLink 2 messages between a vessel's agent and its hull
``vessel_state``     the VesselState payload vessels publish over Zenoh
``zenoh_bus``        the Zenoh key space and session configurations
"""
