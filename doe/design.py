"""A design: points plus how they were made."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from doeflow.doe.diagnostics import DesignDiagnostics, diagnose_design
from doeflow.doe.generators import GENERATORS
from doeflow.doe.models import PolynomialModel
from doeflow.doe.space import DesignSpace

__all__ = ["Design", "make_design", "on_levels"]


@dataclass(frozen=True)
class Design:
    """Points of a design in coded and natural units, with their provenance.

    Attributes
    ----------
    space : DesignSpace
    coded : ndarray, shape (n_runs, n_factors)
    kind : str
    settings : dict
        What the generator reports (``n``, ``seed``, ``criterion``, ``columns``, ...).
    """

    space: DesignSpace
    coded: np.ndarray
    kind: str
    settings: dict[str, Any] = field(default_factory=dict)

    @property
    def points(self) -> pd.DataFrame:
        """Natural units, one column per factor."""
        return self.space.to_natural(self.coded)

    @property
    def n_runs(self) -> int:
        return int(self.coded.shape[0])

    @property
    def columns(self) -> tuple[int, ...] | None:
        cols = self.settings.get("columns")
        return tuple(cols) if cols is not None else None

    def diagnostics(self, model: PolynomialModel | None = None) -> DesignDiagnostics:
        return diagnose_design(self.coded, model, self.space.names)


def make_design(
    space: DesignSpace,
    kind: str,
    *,
    n: int | None = None,
    seed: int | None = None,
    field: str = "doe",
    **options: Any,
) -> Design:
    """Generate a design of ``kind`` over ``space``.

    Parameters
    ----------
    space : DesignSpace
    kind : str
        A :data:`~doe.generators.GENERATORS` name.
    n, seed, options
        Passed to the generator, which rejects what does not apply to it.
    field : str
        Prefix for error messages (``doe``, ``holdout``, ``--``).
    """
    cls = GENERATORS.lookup(kind, f"{field}.kind" if field != "--" else "KIND")
    generator = cls(space.dim, n=n, seed=seed, field=field, **{**cls.space_defaults(space), **options})
    coded = on_levels(space, generator.points())
    return Design(space, coded, kind, generator.describe())


def on_levels(space: DesignSpace, coded: np.ndarray) -> np.ndarray:
    """A generator's coded points with each discrete factor on its levels.

    A factor of ``m`` levels takes level ``i`` on the ``i``-th of ``m`` equal shares of the
    coded range, as an ``m``-level grid is laid out: an LHS then gives every level its
    share of the runs, and a full factorial every level, however unevenly the levels are
    spaced.  (Snapping to the nearest natural value gave the end levels of evenly spaced
    levels half a share, and skipped levels between close ones.)
    """
    coded = np.array(coded, dtype=float)
    for j, factor in enumerate(space.factors):
        if factor.levels:
            m = len(factor.levels)
            index = np.clip(np.floor((coded[:, j] + 1.0) / 2.0 * m + 1e-9), 0, m - 1).astype(int)
            coded[:, j] = factor.to_coded(np.asarray(factor.levels)[index])
    return coded
