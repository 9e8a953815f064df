"""One scenario run in-process: every vessel's controller and hull in lockstep, no processes.

``simulate(scenario, options)`` returns a :class:`SimResult`; it is the fast path for batch
runs and tests, and the reference a lockstep fleet of processes must reproduce.
"""

from .simulator import STATUS_BY_CODE, STATUS_CODES, Series, SimResult, simulate

__all__ = ["STATUS_BY_CODE", "STATUS_CODES", "Series", "SimResult", "simulate"]
