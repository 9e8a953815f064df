"""Studies over many runs: the paper's cases and Table I, the encounter library and random
encounters, the encounter evaluation, the delay and loss sweep, and the benchmarks."""
