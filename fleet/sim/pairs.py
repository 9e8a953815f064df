"""Every pair of a fleet's trajectory at once: distances and the barrier value h of eq. (14).

The simulator asks them when it decides a run has settled; fleet.results.metrics judges runs by
them.
"""

from __future__ import annotations

import numpy as np

from vessel_models.model import ned_velocity


def pairwise_distances(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(T, P) distances for the P = N(N-1)/2 pairs i < j, and the (P, 2) index pairs."""
    N = x.shape[1]
    iu = np.triu_indices(N, 1)
    p = x[:, :, :2]
    d = np.linalg.norm(p[:, iu[0]] - p[:, iu[1]], axis=-1)
    return d, np.column_stack(iu)


def pairwise_barrier(x: np.ndarray, d_min_m: float, k_v_s: float) -> np.ndarray:
    """(T, P) h of eq. (14) for every pair, from positions and velocities."""
    N = x.shape[1]
    iu = np.triu_indices(N, 1)
    p = x[:, iu[0], :2] - x[:, iu[1], :2]
    vel = ned_velocity(x)
    v = vel[:, iu[0]] - vel[:, iu[1]]
    d = np.linalg.norm(p, axis=-1)
    d_dot = np.einsum("tpi,tpi->tp", p, v) / np.maximum(d, 1e-9)
    return d - d_min_m + k_v_s * d_dot
