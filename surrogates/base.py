"""The surrogate plug-in protocol: what the pipeline asks of a surrogate kind.

A surrogate kind is one class: a scikit-learn regressor that also derives from
:class:`Surrogate` and is registered in :data:`doeflow.surrogates.SURROGATES`.  Everything
the pipeline needs comes from the class, never from ``if kind == ...``:

``Options``
    A frozen dataclass: the keys of the study file's ``[surrogates.NAME]`` table (validated
    and documented by the config schema from its fields).
:meth:`from_options`
    The estimator for those options and the design space's bounds.
:meth:`diagnose`, :meth:`describe`
    Its diagnostics record and the extra entries it adds to ``results.json``.
``polynomial`` and :meth:`as_polynomial`
    A surrogate that can state itself as an exact polynomial is *certifiable* (the global
    certificates apply) and the DOE is checked against its model's rank.
``supports_sample_weight``
    Whether local refits may weight points (moving least squares).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

__all__ = ["Surrogate", "PolynomialForm", "NoOptions"]


@dataclass(frozen=True)
class NoOptions:
    """A surrogate kind without options."""


@dataclass(frozen=True)
class PolynomialForm:
    """A fitted polynomial ``sum_k coef[k] prod_j s_j ** powers[k, j]`` in its own coding.

    ``s = (x - center) / half_range`` maps natural units to the surrogate's coded units.
    """

    powers: np.ndarray
    coefficients: np.ndarray
    center: np.ndarray
    half_range: np.ndarray


class Surrogate:
    """Mixin of every registered surrogate (use before ``RegressorMixin, BaseEstimator``)."""

    name: ClassVar[str]
    Options: ClassVar[type] = NoOptions
    polynomial: ClassVar[bool] = False
    supports_sample_weight: ClassVar[bool] = False

    @classmethod
    def from_options(cls, options: Any, *, input_bounds: np.ndarray, random_state: int | None = None):
        """A new, unfitted estimator for ``options`` (an instance of :attr:`Options`)."""
        raise NotImplementedError

    def diagnose(self, X, y, X_holdout=None, y_holdout=None):
        """The :class:`~doeflow.surrogates.diagnostics.SurrogateDiagnostics` of the fitted model."""
        raise NotImplementedError

    def describe(self, response: str) -> dict[str, Any]:
        """Extra ``results.json`` entries for this fit (equation, length scales, ...)."""
        return {}

    def as_polynomial(self) -> PolynomialForm | None:
        """The fitted model as an exact polynomial, or None if it is not one."""
        return None
