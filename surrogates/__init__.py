"""Surrogates: scikit-learn estimators for response surfaces, and their diagnostics.

Registry :data:`SURROGATES`: ``quadratic`` (any polynomial form) and ``gp``.
"""

from doeflow.registry import Registry
from doeflow.surrogates.base import NoOptions, PolynomialForm, Surrogate
from doeflow.surrogates.diagnostics import CoefficientRow, SurrogateDiagnostics, diagnose
from doeflow.surrogates.gp import GaussianProcessSurrogate, GPOptions
from doeflow.surrogates.quadratic import QuadraticOptions, QuadraticSurrogate, RankDeficientWarning
from doeflow.surrogates.transform import TRANSFORMS, TransformedSurrogate

#: Surrogate kinds by name: the plug-in point (see :class:`Surrogate`).
SURROGATES = Registry("surrogate kind")
SURROGATES.register("quadratic")(QuadraticSurrogate)
SURROGATES.register("gp")(GaussianProcessSurrogate)

__all__ = [
    "SURROGATES",
    "Surrogate",
    "PolynomialForm",
    "NoOptions",
    "QuadraticOptions",
    "GPOptions",
    "QuadraticSurrogate",
    "GaussianProcessSurrogate",
    "RankDeficientWarning",
    "TRANSFORMS",
    "TransformedSurrogate",
    "SurrogateDiagnostics",
    "CoefficientRow",
    "diagnose",
]
