"""Design of experiments: factors and design spaces, generators, diagnostics.

Generators produce coded points in ``[-1, 1]``; the :class:`DesignSpace` maps them to
natural units.  Registry: :data:`GENERATORS`.
"""

from doeflow.doe.arrays import OrthogonalArray, array_label, orthogonal_arrays, refused_arrays, strength2_violations
from doeflow.doe.assign import ColumnAssignment, assign_columns
from doeflow.doe.design import Design, make_design
from doeflow.doe.diagnostics import DesignDiagnostics, d_efficiency, diagnose_design, prediction_leverage
from doeflow.doe.generators import GENERATORS, LHS_CRITERIA, Generator
from doeflow.doe.models import FORMS, PolynomialModel
from doeflow.doe.space import DesignSpace, Factor

__all__ = [
    "GENERATORS",
    "LHS_CRITERIA",
    "FORMS",
    "Generator",
    "Factor",
    "DesignSpace",
    "Design",
    "make_design",
    "PolynomialModel",
    "prediction_leverage",
    "OrthogonalArray",
    "orthogonal_arrays",
    "refused_arrays",
    "array_label",
    "strength2_violations",
    "ColumnAssignment",
    "assign_columns",
    "DesignDiagnostics",
    "diagnose_design",
    "d_efficiency",
]
