"""Judging and writing a run, however it ran: metrics (smallest distance, arrival, deadlock,
thruster use), the summary and its verdict, the output files and the figures."""
