"""MCAP recording and Rerun replay of fleet traffic. Filled in by the recording work (issue 4)."""
