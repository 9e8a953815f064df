"""Wire formats and transports (MAVLink profile, Zenoh bus, link impairment).

Knows nothing of control. Filled in by the fleet-of-processes work (issue 3).
"""
