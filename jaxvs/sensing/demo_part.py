"""The part ``jaxvs demo`` servoes on: an asymmetric L-shaped part known by its keypoints alone.

It has no mesh, so it is not one of the :mod:`jaxvs.objects` parts (which are rendered and scored
by ADD on their vertices); a servo needs only the 2D-3D correspondences of its keypoints, which is
all the demo, the benchmarks and the tests that use it ask of a part.
"""

from __future__ import annotations

import numpy as np

__all__ = ["demo_keypoints"]


def demo_keypoints() -> np.ndarray:
    """Nine keypoints (9, 3), m, of an asymmetric 6 x 4 x 3 cm L-shaped part: eight on its
    corners and edges, and its centre (float64)."""
    return np.array(
        [
            [-0.030, -0.020, 0.000],
            [0.030, -0.020, 0.000],
            [0.030, 0.020, 0.000],
            [-0.030, 0.020, 0.000],
            [-0.030, -0.020, 0.030],
            [-0.010, -0.020, 0.030],
            [-0.010, 0.020, 0.015],
            [0.020, 0.010, 0.010],
            [0.000, 0.000, 0.010],
        ]
    )
