"""Optimisers: SQP, alpha-sweep Pareto fronts, cvxpy certificates and sparse fits, refinement,
adaptive infill.

Every optimiser returns :class:`OptResult`.  Registry: :data:`METHODS`.
"""

from doeflow.optimizers.adaptive import ACQUISITIONS, AdaptiveResult, adaptive_infill
from doeflow.optimizers.certify import Certificate, certify, moment_relaxation
from doeflow.optimizers.polynomial import Polynomial
from doeflow.optimizers.problem import (
    BatchEvaluator,
    Constraint,
    EvaluatorResponse,
    FunctionResponse,
    Problem,
    Response,
    SurrogateResponse,
    WeightedResponse,
)
from doeflow.optimizers.refine import Confirmation, Refinement, RefinementStep, confirm, direct_optimize, refine
from doeflow.optimizers.result import STATUS, OptResult, StartSpread
from doeflow.optimizers.sparse import SparseFit, lasso_select
from doeflow.optimizers.method import LocalRun, Method
from doeflow.optimizers.sqp import METHODS, kkt, minimize
from doeflow.optimizers.sweep import Sweep, SweepPoint, alpha_sweep, hypervolume_2d, nondominated

__all__ = [
    "ACQUISITIONS",
    "AdaptiveResult",
    "adaptive_infill",
    "METHODS",
    "Method",
    "LocalRun",
    "STATUS",
    "minimize",
    "kkt",
    "OptResult",
    "StartSpread",
    "Problem",
    "Response",
    "FunctionResponse",
    "SurrogateResponse",
    "EvaluatorResponse",
    "BatchEvaluator",
    "WeightedResponse",
    "Constraint",
    "Polynomial",
    "alpha_sweep",
    "Sweep",
    "SweepPoint",
    "hypervolume_2d",
    "nondominated",
    "certify",
    "moment_relaxation",
    "Certificate",
    "lasso_select",
    "SparseFit",
    "confirm",
    "refine",
    "direct_optimize",
    "Confirmation",
    "Refinement",
    "RefinementStep",
]
