"""A fleet of processes: the launcher behind ``fleet up`` (router, recorder, one hull-sitl and one
vehicle-agent per vessel), the Zenoh router process, and what a run's recording says about it."""
