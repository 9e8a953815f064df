"""MCAP recording of fleet traffic, its Rerun replay and live view, and tlog export (docs/recordings.md)."""
