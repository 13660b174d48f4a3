"""The penalty behind :class:`~dmm_rl.FailureMemory`, one idea per module.

- :mod:`~dmm_rl.kernels.dense`: the exact kernel (Gaussian or donut) and the partial aggregates.
- :mod:`~dmm_rl.kernels.tiled`: the tiled index and its error bound (``ATOL + RTOL * P``).
- :mod:`~dmm_rl.kernels.stamps`: which points a cached partial covers.
- :mod:`~dmm_rl.kernels.backend`: :class:`PenaltyBackend`, the one object that picks the path.
"""

from dmm_rl.kernels.backend import PENALTY_MODES, PenaltyBackend
from dmm_rl.kernels.dense import AGGREGATES, KERNELS, dense_partial
from dmm_rl.kernels.tiled import ATOL, RTOL, TileIndex

__all__ = [
    "AGGREGATES",
    "ATOL",
    "KERNELS",
    "PENALTY_MODES",
    "RTOL",
    "PenaltyBackend",
    "TileIndex",
    "dense_partial",
]
