"""The ``lhsmu`` Latin hypercube (multidimensional uniformity).

Deutsch and Deutsch (2012), "Latin hypercube sampling with multidimensional uniformity",
J. Statistical Planning and Inference 142(3), 763-772: draw ``M n`` uniform points, remove
one at a time the point whose two nearest remaining neighbours are closest on average
until ``n`` are left, then move each point within its own cell of the Latin grid: in every
coordinate, the point of rank ``r`` takes a value in the ``r``-th of ``n`` equal strata.

Two things differ from ``pyDOE3.lhs(criterion="lhsmu")`` (pyDOE3 1.x), which doeflow used
before:

* pyDOE3 places the point of index ``argsort[j]`` in stratum ``j``, not the point of rank
  ``j``.  That pairs each coordinate's strata with other points than the selected ones, so
  its design spreads no better than a plain random Latin hypercube (the median least
  distance between points over 20 seeds, 30 points in 3 factors: 0.099 against 0.101;
  0.201 here).
* pyDOE3 sorts the whole masked distance matrix after every removal, ``(M n)^2 log``
  work for each of ``(M - 1) n`` removals: 8 s at 100 points in 4 factors, 55 s at 200,
  387 s at 400.  Here each point keeps its two nearest distances and only the points
  whose neighbour was removed look again.

The candidates, the removals and their tie-breaking, and the random draws are pyDOE3's
(tested against it); a stratum's draws go to the factors in order.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import distance

__all__ = ["lhsmu", "lhsmu_candidates", "LHSMU_OVERSAMPLING"]

#: Candidate points per design point (``M`` of the paper, fixed at 5 as in pyDOE3).
LHSMU_OVERSAMPLING = 5


def _two_nearest(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The smallest and second-smallest entry of each row."""
    two = np.sort(np.partition(rows, 1, axis=1)[:, :2], axis=1)
    return two[:, 0], two[:, 1]


def lhsmu_candidates(n_factors: int, n_samples: int, rng: np.random.Generator) -> np.ndarray:
    """The ``n_samples`` of ``M n_samples`` uniform points that survive the removals.

    Returns
    -------
    ndarray, shape (n_samples, n_factors)
        In the order they were drawn.
    """
    n_candidates = LHSMU_OVERSAMPLING * n_samples
    points = rng.uniform(size=(n_candidates, n_factors))
    dist = distance.cdist(points, points, metric="euclidean")
    np.fill_diagonal(dist, np.inf)  # a point is not its own neighbour
    first, second = np.empty(n_candidates), np.empty(n_candidates)
    for lo in range(0, n_candidates, 512):  # in row blocks: np.partition copies what it sorts
        first[lo:lo + 512], second[lo:lo + 512] = _two_nearest(dist[lo:lo + 512])
    alive = np.ones(n_candidates, dtype=bool)
    for _ in range(n_candidates - n_samples):
        # The mean of the two nearest as pyDOE3's masked mean forms it: (d1 + d2) / 2.
        crowding = np.where(alive, (first + second) / 2, np.inf)
        worst = int(np.argmin(crowding))  # the first of ties, as numpy.ma.argmin
        alive[worst] = False
        dist[:, worst] = np.inf
        # Only a point that had the removed one among its two nearest has new neighbours.
        stale = np.flatnonzero(alive & (dist[worst] <= second))
        if stale.size:
            first[stale], second[stale] = _two_nearest(dist[stale])
    return points[alive]


def lhsmu(n_factors: int, n_samples: int, rng: np.random.Generator) -> np.ndarray:
    """A Latin hypercube of ``n_samples`` points on ``[0, 1]^n_factors`` (the unit cube).

    Parameters
    ----------
    n_factors : int
    n_samples : int
        At least 2.
    rng : numpy.random.Generator
        Consumed as ``pyDOE3.lhs(..., criterion="lhsmu", seed=rng)`` consumes it.

    Returns
    -------
    ndarray, shape (n_samples, n_factors)
        Point ``i`` lies in the strata of :func:`lhsmu_candidates`' point ``i``'s ranks.
    """
    points = lhsmu_candidates(n_factors, n_samples, rng)
    ranks = np.argsort(np.argsort(points, axis=0), axis=0)
    # Stratum s's value in factor j is the j-th of its draws.
    offsets = np.empty((n_samples, n_factors))
    for stratum in range(n_samples):
        offsets[stratum] = rng.uniform(stratum / n_samples, (stratum + 1) / n_samples, size=n_factors)
    return offsets[ranks, np.arange(n_factors)]
