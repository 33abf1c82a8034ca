"""DOE generators: small objects that produce points in coded units ``[-1, 1]``.

Like SciPy's ``QMCEngine``, a generator knows nothing about natural units; the
:class:`~doe.space.DesignSpace` scales its points.  One registry, :data:`GENERATORS`:

* Taguchi orthogonal arrays from pyDOE3 that pass the strength-2 check, by true label
  (``L27(3^13)``) and, where unambiguous, by short name (``L27``, ``L9``, ``L18``, ...),
  with model-aware column assignment;
* ``lhs``: Latin hypercube through pyDOE3 (criteria ``maximin``, ``centermaximin``,
  ``correlation``, ``center``, ``random``) and doeflow's own ``lhsmu``, seeded;
* ``full-factorial``, ``ccd`` (face-centred; inscribed rotatable, every point within the
  bounds; circumscribed rotatable, axial points beyond them; on every corner through
  pyDOE3, or on a resolution V fraction) and ``box-behnken`` (through pyDOE3, and Box and
  Behnken's tables for 6 and 7 factors).

Every generator also takes ``center`` (centre runs; the composite designs place their own)
and ``replicates`` (the whole design repeated).  A deterministic simulator gives identical
replicates, so the composite designs default to one centre point; a simulator with noise
(a stochastic model, a physical test rig behind ``python:``) needs replicates for the
ANOVA's pure error and lack-of-fit test.
"""

from __future__ import annotations

import itertools
from collections import Counter
from typing import Any, ClassVar

import numpy as np

from doeflow.doe.arrays import OrthogonalArray, orthogonal_arrays
from doeflow.doe.assign import ColumnAssignment, assign_columns, score_columns
from doeflow.doe.lhsmu import lhsmu
from doeflow.doe.models import PolynomialModel
from doeflow.errors import ConfigError, DesignError
from doeflow.registry import Registry

__all__ = [
    "GENERATORS",
    "Generator",
    "OrthogonalArrayGenerator",
    "LatinHypercube",
    "FullFactorial",
    "CentralComposite",
    "BoxBehnken",
    "LHS_CRITERIA",
]

GENERATORS = Registry("DOE kind")

LHS_CRITERIA = ("maximin", "centermaximin", "correlation", "lhsmu", "center", "random")
#: Central composite variants: face-centred; inscribed (rotatable, every point within the
#: bounds); circumscribed (rotatable, the factorial points on the bounds and the axial
#: points beyond them).
CCD_VARIANTS = ("face", "inscribed", "circumscribed")

#: A CCD's factorial part: every corner, or the smallest fraction of resolution V (main
#: effects and two-factor interactions clear of each other), which the quadratic needs.
CCD_FRACTIONS = ("full", "resolution-v")

#: Generators of the smallest resolution V fractions 2^(k-p) (Montgomery, Design and Analysis
#: of Experiments, Table 8.14): the added factors as products of the first k - p (0-based).
#: Below 5 factors no fraction has resolution V.
RESOLUTION_V_GENERATORS = {
    5: ((0, 1, 2, 3),),                                # E = ABCD (16 runs)
    6: ((0, 1, 2, 3, 4),),                             # F = ABCDE (32, resolution VI)
    7: ((0, 1, 2, 3, 4, 5),),                          # G = ABCDEF (64, resolution VII)
    8: ((0, 1, 2, 3), (0, 1, 4, 5)),                   # G = ABCD, H = ABEF (64)
    9: ((0, 2, 3, 5, 6), (1, 2, 4, 5, 6)),             # H = ACDFG, J = BCEFG (128, resolution VI)
    10: ((0, 1, 2, 6), (1, 2, 3, 4), (0, 2, 3, 5)),    # H = ABCG, J = BCDE, K = ACDF (128)
}


def two_level_fraction(n_factors: int, generators: tuple[tuple[int, ...], ...] = ()) -> np.ndarray:
    """The 2^(k-p) fraction: a full two-level factorial in the first ``k - p`` factors (the
    first factor alternating slowest, as pyDOE3 lists it) and each added factor the product
    of the columns its generator names."""
    base = n_factors - len(generators)
    cube = np.array(list(itertools.product((-1.0, 1.0), repeat=base)))
    added = [np.prod(cube[:, list(word)], axis=1) for word in generators]
    return np.column_stack([cube, *added]) if added else cube


#: Options every generator takes: added centre runs and replicates of the whole design.
COMMON_OPTIONS = ("center", "replicates")

#: Most runs a design may have (after centre runs and replicates).
MAX_RUNS = 1_000_000

#: LHS criteria that compare every pair of points, and the most points each may take:
#: maximin's distances peak at ~0.9 GB at 10,000 points, lhsmu's (of 5 n candidates) at
#: ~1 GB at 2,000 (7 s); both grow as n^2.
PAIRWISE_LIMITS = {"maximin": 10_000, "centermaximin": 10_000, "lhsmu": 2_000}

#: LHS criteria that choose among ``iterations`` random candidates.
ITERATED_CRITERIA = ("maximin", "centermaximin", "correlation")


class Generator:
    """Base class.

    Parameters
    ----------
    n_factors : int
    n : int, optional
        Number of points, for sampling kinds only.
    seed : int, optional
        For seeded kinds only.
    **options
        Kind-specific options (see each class's ``options``).
    """

    name: ClassVar[str] = ""
    sampling: ClassVar[bool] = False
    seeded: ClassVar[bool] = False
    options: ClassVar[tuple[str, ...]] = ()
    #: Takes the surrogate's polynomial model (``model`` option) to choose its columns.
    model_aware: ClassVar[bool] = False
    #: Places its own centre points (``center``); other kinds get them appended.
    own_center: ClassVar[bool] = False

    def __init__(self, n_factors: int, *, n: int | None = None, seed: int | None = None, field: str = "doe", **options: Any):
        self.field = field
        if n_factors < 1:
            raise ConfigError(f"{field}: at least one factor is needed")
        self.n_factors = int(n_factors)
        if n is not None and not self.sampling:
            raise ConfigError(f"{self.path('n')}: does not apply to {self.name} (a design of fixed size)")
        if self.sampling and n is None:
            raise ConfigError(f"{self.path('n')}: {self.name} needs the number of points")
        if n is not None and (isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 2):
            raise ConfigError(f"{self.path('n')}: must be an integer >= 2, got {n!r}")
        if n is not None and n > MAX_RUNS:
            raise ConfigError(f"{self.path('n')}: at most {MAX_RUNS:,} points, got {n:,}")
        if seed is not None and not self.seeded:
            raise ConfigError(f"{self.path('seed')}: does not apply to {self.name} (it is deterministic)")
        for key in options:
            if key not in self.options and key not in COMMON_OPTIONS:
                valid = ", ".join(self.path(o) for o in dict.fromkeys(self.options + COMMON_OPTIONS))
                raise ConfigError(f"{self.path(key)}: does not apply to {self.name}; its options: {valid}")
        self.n = None if n is None else int(n)
        self.seed = seed
        self.settings = dict(options)

    @classmethod
    def space_defaults(cls, space) -> dict[str, Any]:
        """Option defaults that depend on the factors (a full factorial's level counts)."""
        return {}

    def path(self, key: str) -> str:
        """How to name an option in messages: ``doe.criterion`` in a study, ``--criterion`` on the CLI."""
        if self.field == "--":
            return "--" + key.replace("_", "-")
        return f"{self.field}.{key}"

    def too_few_factors(self, least: int) -> ConfigError:
        """The error for a kind that needs ``least`` factors: on ``doe.kind`` in a study, ``--factor`` on the CLI."""
        where = "--factor" if self.field == "--" else self.path("kind")
        return ConfigError(f"{where}: {self.name} needs at least {least} factors, got {self.n_factors}")

    def generate(self) -> np.ndarray:
        """Points in coded units, shape ``(n_runs, n_factors)``."""
        raise NotImplementedError

    def _count(self, key: str, default: int, minimum: int) -> int:
        value = self.settings.get(key, default)
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
            raise ConfigError(f"{self.path(key)}: must be an integer >= {minimum}, got {value!r}")
        return int(value)

    def points(self) -> np.ndarray:
        """The design: :meth:`generate`, then ``center`` added centre runs (kinds that do not
        place their own) and the whole of it repeated ``replicates`` times.

        Replicated runs stay separate runs (the point store keys them by replicate), so a
        simulator with noise gives the pure error that the ANOVA's lack-of-fit test needs.
        """
        D = np.asarray(self.generate(), dtype=float)
        if not self.own_center:
            center = self._count("center", 0, 0)
            if center:
                D = np.vstack([D, np.zeros((center, self.n_factors))])
        replicates = self._count("replicates", 1, 1)
        if len(D) * replicates > MAX_RUNS:
            raise ConfigError(f"{self.path('replicates')}: {len(D):,} runs x {replicates:,} is "
                              f"{len(D) * replicates:,} runs, more than {MAX_RUNS:,}")
        return np.tile(D, (replicates, 1))

    def describe(self) -> dict[str, Any]:
        """What was generated and how (for results and tracking)."""
        out: dict[str, Any] = {"kind": self.name}
        if self.n is not None:
            out["n"] = self.n
        if self.seeded:
            out["seed"] = self.seed
        for key, value in self.settings.items():
            out[key] = value.form if isinstance(value, PolynomialModel) else value
        return out


class OrthogonalArrayGenerator(Generator):
    """A verified orthogonal array with factors assigned to columns.

    Options
    -------
    model : PolynomialModel, optional
        The model to estimate; chooses the columns (default: the quadratic model).
    columns : tuple of int, optional
        Explicit 1-based columns in factor order (overrides the model-aware choice, which
        is then only checked).
    """

    array: ClassVar[OrthogonalArray]
    options = ("model", "columns")
    model_aware = True

    def __init__(self, n_factors, **kwargs):
        super().__init__(n_factors, **kwargs)
        self.columns_: tuple[int, ...] | None = None
        self.assignment_: ColumnAssignment | None = None

    def generate(self) -> np.ndarray:
        oa = self.array
        model = self.settings.get("model") or PolynomialModel("quadratic", self.n_factors)
        if model.n_features != self.n_factors:
            raise ConfigError(f"{self.path('model')}: has {model.n_features} factors, the design {self.n_factors}")
        columns = self.settings.get("columns")
        if columns is not None:
            columns = tuple(int(c) for c in columns)
            if len(columns) != self.n_factors:
                raise ConfigError(f"{self.path('columns')}: needs {self.n_factors} columns, got {len(columns)}")
            if len(set(columns)) != len(columns) or any(c < 1 or c > oa.n_columns for c in columns):
                raise ConfigError(f"{self.path('columns')}: must be distinct, between 1 and {oa.n_columns}")
            rank, d_eff = score_columns(oa, columns, model)
            if rank < model.n_terms:
                raise DesignError(
                    f"{oa.label} columns {list(columns)} cannot estimate the {model.form} model: "
                    f"rank {rank} < {model.n_terms} terms"
                )
            self.assignment_ = ColumnAssignment(columns, rank, model.n_terms, d_eff, 1, search="given")
        else:
            self.assignment_ = assign_columns(oa, model)
        self.columns_ = self.assignment_.columns
        return oa.coded(self.columns_)

    def describe(self):
        out = super().describe()
        out["array"] = self.array.label
        if self.columns_ is not None:
            out["columns"] = list(self.columns_)
        return out


def _register_arrays() -> None:
    arrays = orthogonal_arrays()
    short_counts = Counter(oa.short_name for oa in arrays.values())
    for label, oa in sorted(arrays.items(), key=lambda item: (item[1].n_runs, item[0])):
        cls = type(f"OA_{label}", (OrthogonalArrayGenerator,), {"array": oa, "__doc__": f"The {label} orthogonal array."})
        names = [label] + ([oa.short_name] if short_counts[oa.short_name] == 1 else [])
        for name in names:
            GENERATORS[name] = cls
        cls.name = names[-1]


_register_arrays()


def _unit_to_coded(H: np.ndarray) -> np.ndarray:
    return 2.0 * np.asarray(H, dtype=float) - 1.0


@GENERATORS.register("lhs")
class LatinHypercube(Generator):
    """Latin hypercube through ``pyDOE3.lhs``: one point per stratum in every factor.

    Options
    -------
    criterion : {"maximin", "centermaximin", "correlation", "lhsmu", "center", "random"}
        Default ``maximin``.  ``random`` and ``center`` cost nothing extra and suit very
        large designs; ``maximin``, ``centermaximin`` and ``correlation`` keep the best of
        ``iterations`` random hypercubes; ``lhsmu`` keeps the most evenly spread of 5 n
        uniform points (:mod:`doeflow.doe.lhsmu`).  The criteria that compare every pair of
        points take at most :data:`PAIRWISE_LIMITS` points.
    iterations : int
        Default 5 (the iterated criteria only).
    """

    sampling = True
    seeded = True
    options = ("criterion", "iterations")

    def __init__(self, n_factors, **kwargs):
        super().__init__(n_factors, **kwargs)
        criterion = self.settings.setdefault("criterion", "maximin")
        if criterion not in LHS_CRITERIA:
            raise ConfigError(
                f"{self.path('criterion')}: unknown value {criterion!r}; valid: {', '.join(LHS_CRITERIA)}"
            )
        if criterion == "correlation" and (self.n_factors < 2 or self.n < 3):
            # Two points are always perfectly correlated; one column has nothing to decorrelate.
            raise ConfigError(
                f"{self.path('criterion')}: correlation needs at least 2 factors and 3 points "
                f"(got {self.n_factors} factors, {self.n} points)"
            )
        iterations = self.settings.get("iterations")
        if iterations is not None and (isinstance(iterations, bool) or not isinstance(iterations, int) or iterations < 1):
            raise ConfigError(f"{self.path('iterations')}: must be an integer >= 1, got {iterations!r}")
        if iterations is not None and criterion not in ITERATED_CRITERIA:
            raise ConfigError(f"{self.path('iterations')}: does not apply to criterion {criterion!r}; "
                              f"it applies to {', '.join(ITERATED_CRITERIA)}")
        limit = PAIRWISE_LIMITS.get(criterion)
        if limit is not None and self.n > limit:
            raise ConfigError(
                f"{self.path('criterion')}: {criterion} compares every pair of points, and its memory "
                f"grows as n^2: at most {limit:,} points, got {self.n:,}; for more use "
                f"criterion = \"correlation\" or \"random\"")

    def generate(self) -> np.ndarray:
        import pyDOE3

        criterion = self.settings["criterion"]
        if criterion == "lhsmu":  # pyDOE3's misplaces its points and costs (5 n)^3 (doe/lhsmu.py)
            return _unit_to_coded(lhsmu(self.n_factors, self.n, np.random.default_rng(self.seed)))
        H = pyDOE3.lhs(
            self.n_factors,
            samples=self.n,
            criterion=None if criterion == "random" else criterion,
            iterations=self.settings.get("iterations"),
            seed=np.random.default_rng(self.seed),
        )
        return _unit_to_coded(H)


@GENERATORS.register("full-factorial")
class FullFactorial(Generator):
    """Every combination of equally spaced levels (``pyDOE3.fullfact``).

    Options
    -------
    levels : int or tuple of int
        Levels per factor (default 3); a factor with discrete levels uses their count.
    """

    options = ("levels",)

    @classmethod
    def space_defaults(cls, space) -> dict[str, Any]:
        if not any(f.levels for f in space.factors):
            return {}
        return {"levels": [len(f.levels) if f.levels else 3 for f in space.factors]}

    def _levels(self) -> list[int]:
        levels = self.settings.get("levels", 3)
        if isinstance(levels, (int, np.integer)) and not isinstance(levels, bool):
            levels = [int(levels)] * self.n_factors
        levels = list(levels)
        if len(levels) != self.n_factors:
            raise ConfigError(f"{self.path('levels')}: give one count or {self.n_factors} counts, got {len(levels)}")
        if any(isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 2 for v in levels):
            raise ConfigError(f"{self.path('levels')}: every count must be an integer >= 2")
        total = int(np.prod(levels))
        if total > MAX_RUNS:
            raise ConfigError(f"{self.path('levels')}: {total:,} runs is too many (at most {MAX_RUNS:,})")
        return [int(v) for v in levels]

    def generate(self) -> np.ndarray:
        import pyDOE3

        levels = self._levels()
        F = pyDOE3.fullfact(levels)
        return -1.0 + 2.0 * F / (np.asarray(levels, dtype=float) - 1.0)


@GENERATORS.register("ccd")
class CentralComposite(Generator):
    """Central composite design (``pyDOE3.ccdesign``).

    Options
    -------
    variant : {"face", "inscribed", "circumscribed"}
        ``face`` (default): axial points on the faces (alpha = 1).  ``inscribed``: the
        rotatable design scaled so the axial points sit on the bounds and the factorial
        points inside them; every point stays within the bounds.  ``circumscribed``: the
        rotatable design with the factorial points on the bounds and the axial points at
        ``alpha = (2^k)^(1/4)`` coded units, beyond them (the factor's model must accept
        those values; the optimisers still search within the bounds).
    center : int
        Centre points (default 1).
    fraction : {"full", "resolution-v"}
        The factorial part: ``full`` (default) every one of the ``2^k`` corners;
        ``resolution-v`` the smallest fraction of resolution V from 5 factors on
        (:data:`RESOLUTION_V_GENERATORS`: 16 corners instead of 32 for 5 factors, 64
        instead of 256 for 8), which still estimates the full quadratic.  The rotatable
        ``alpha`` is the fourth root of the factorial part's runs.
    """

    options = ("variant", "center", "fraction")
    own_center = True

    def generate(self) -> np.ndarray:
        import pyDOE3

        if self.n_factors < 2:
            raise self.too_few_factors(2)
        variant = self.settings.get("variant", "face")
        if variant not in CCD_VARIANTS:
            raise ConfigError(f"{self.path('variant')}: unknown value {variant!r}; valid: {', '.join(CCD_VARIANTS)}")
        center = self.settings.get("center", 1)
        if isinstance(center, bool) or not isinstance(center, int) or center < 0:
            raise ConfigError(f"{self.path('center')}: must be an integer >= 0, got {center!r}")
        fraction = self.settings.get("fraction", "full")
        if fraction not in CCD_FRACTIONS:
            raise ConfigError(f"{self.path('fraction')}: unknown value {fraction!r}; valid: {', '.join(CCD_FRACTIONS)}")
        # Below 5 factors only the full factorial has resolution V: pyDOE3's design, as "full".
        generators = RESOLUTION_V_GENERATORS.get(self.n_factors) if fraction == "resolution-v" else None
        if fraction == "resolution-v" and self.n_factors > max(RESOLUTION_V_GENERATORS):
            raise ConfigError(f"{self.path('fraction')}: resolution-v is tabled for 5 to "
                              f"{max(RESOLUTION_V_GENERATORS)} factors, got {self.n_factors}")
        if generators is not None:
            cube = two_level_fraction(self.n_factors, generators)
            alpha = 1.0 if variant == "face" else len(cube) ** 0.25
            axial = np.vstack([sign * alpha * np.eye(self.n_factors)[i]
                               for i in range(self.n_factors) for sign in (-1.0, 1.0)])
            D = np.vstack([cube, np.zeros((center, self.n_factors)), axial])  # pyDOE3's order
            return D / alpha if variant == "inscribed" else D
        if variant == "face":
            D = pyDOE3.ccdesign(self.n_factors, center=(center, 0), alpha="orthogonal", face="faced")
        else:
            D = pyDOE3.ccdesign(self.n_factors, center=(center, 0), alpha="rotatable", face=variant)
        return np.asarray(D, dtype=float)


#: Box and Behnken's (1960) designs for 6 and 7 factors: each block (1-based factors) runs
#: its factors over the 2^3 corners with the others at their centre.  6 factors: 48 runs
#: (pyDOE3's every-pair construction, right for 3 to 5 factors, makes 60); 7 factors, the
#: blocks of the Fano plane's balanced incomplete block design: 56 runs (pyDOE3: 84).
BOX_BEHNKEN_BLOCKS = {
    6: ((1, 2, 4), (2, 3, 5), (3, 4, 6), (1, 4, 5), (2, 5, 6), (1, 3, 6)),
    7: ((4, 5, 6), (1, 6, 7), (2, 5, 7), (1, 2, 4), (3, 4, 7), (1, 3, 5), (2, 3, 6)),
}


@GENERATORS.register("box-behnken")
class BoxBehnken(Generator):
    """Box-Behnken design: edge midpoints plus centre points.

    3 to 5 factors and 8 or more through ``pyDOE3.bbdesign`` (a 2^2 factorial on every
    pair of factors, the others at their centre, which is Box and Behnken's design up to 5
    factors); 6 and 7 factors from Box and Behnken's tables (:data:`BOX_BEHNKEN_BLOCKS`),
    as R's ``rsm::bbd`` and MATLAB's ``bbdesign`` give them.

    Options
    -------
    center : int
        Centre points (default 1).
    """

    options = ("center",)
    own_center = True

    def generate(self) -> np.ndarray:
        import pyDOE3

        if self.n_factors < 3:
            raise self.too_few_factors(3)
        center = self.settings.get("center", 1)
        if isinstance(center, bool) or not isinstance(center, int) or center < 1:
            raise ConfigError(f"{self.path('center')}: must be an integer >= 1, got {center!r}")
        blocks = BOX_BEHNKEN_BLOCKS.get(self.n_factors)
        if blocks is None:
            return np.asarray(pyDOE3.bbdesign(self.n_factors, center=center), dtype=float)
        corners = np.array(list(itertools.product((-1.0, 1.0), repeat=3)))
        runs = []
        for block in blocks:
            part = np.zeros((len(corners), self.n_factors))
            part[:, np.asarray(block) - 1] = corners
            runs.append(part)
        return np.vstack(runs + [np.zeros((center, self.n_factors))])


#: ``bbd``, the usual abbreviation, is the same generator.
GENERATORS["bbd"] = BoxBehnken
