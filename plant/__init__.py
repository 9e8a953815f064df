"""The simulated vessel: eq. (4) integrated (``dynamics``; ``compiled`` is the same step compiled,
for the in-process simulator), a hull without I/O (``hull``), its small config (``config``) and
the ``hull-sitl`` process that serves it over MAVLink (``sitl``).

It knows the vessel model (``vessel_models``) and the wire (``bridge``), never the controller,
the launcher or the scenario format: a boat does not know who drives it.
"""
