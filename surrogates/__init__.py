"""Surrogates: scikit-learn estimators for response surfaces, and their diagnostics.

Registry :data:`SURROGATES`: ``quadratic`` (any polynomial form) and ``gp``.
"""

from doeflow.registry import Registry
from surrogates.diagnostics import CoefficientRow, SurrogateDiagnostics, diagnose
from surrogates.gp import GaussianProcessSurrogate
from surrogates.quadratic import QuadraticSurrogate, RankDeficientWarning

SURROGATES = Registry("surrogate kind")
SURROGATES["quadratic"] = QuadraticSurrogate
SURROGATES["gp"] = GaussianProcessSurrogate

__all__ = [
    "SURROGATES",
    "QuadraticSurrogate",
    "GaussianProcessSurrogate",
    "RankDeficientWarning",
    "SurrogateDiagnostics",
    "CoefficientRow",
    "diagnose",
]
