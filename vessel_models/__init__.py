"""Vessel models: what a hull type is (mass, damping, thrusters, limits), shipped by name or read by path.

``vessel_models.loader.load_model("milliampere")`` (or ``"csad"``, or a path to a vessel TOML
file) returns the model and, untouched, the tables of the file that hold controller defaults
(``CONTROLLER_TABLES``: the paper's Table II for that hull). The numbers and their
sources are in the data files themselves (``data/milliampere.toml``, ``data/csad.toml``).
The controller (``vehicle_agent.vessel_spec``) and the simulated hull (``plant``) both load
their vessel through here; the equations are in :mod:`vessel_models.model`.
:mod:`vessel_models.blas` lets compiled code compute numpy's products of the model's maps to
the bit (the allocation's compiled tick and the simulator's plant use it).
"""
