"""Design spaces, generators, orthogonal arrays and model-aware column assignment."""

from __future__ import annotations

import itertools

import numpy as np
import pandas as pd
import pyDOE3
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from doeflow.doe import (
    GENERATORS,
    DesignSpace,
    Factor,
    PolynomialModel,
    assign_columns,
    prediction_leverage,
    diagnose_design,
    make_design,
    orthogonal_arrays,
    refused_arrays,
)
from doeflow.doe.arrays import verify
from doeflow.doe.generators import OrthogonalArrayGenerator
from doeflow.errors import ConfigError, DesignError

SPACE = DesignSpace.from_bounds({"k": (18000, 30000), "c": (600, 1800), "b": (5, 35), "kt": (50000, 90000)})
QUADRATIC = PolynomialModel("quadratic", 4)
INTERACTION = PolynomialModel("interaction", 4, (0, 1, 2))


# ------------------------------------------------------------------ orthogonal arrays


@pytest.mark.parametrize("label", sorted(orthogonal_arrays()))
def test_every_shipped_array_has_strength_two_and_balance(label):
    a = orthogonal_arrays()[label].array
    n = a.shape[0]
    for j in range(a.shape[1]):
        _, counts = np.unique(a[:, j], return_counts=True)
        assert len(set(counts)) == 1  # level balance
    for i, j in itertools.combinations(range(a.shape[1]), 2):
        si, sj = len(np.unique(a[:, i])), len(np.unique(a[:, j]))
        table = np.zeros((si, sj), dtype=int)
        np.add.at(table, (a[:, i], a[:, j]), 1)
        assert np.all(table == n // (si * sj)), (label, i, j)


def test_labels_are_computed_and_the_corrupt_array_is_refused():
    labels = set(orthogonal_arrays())
    assert "L27(3^13)" in labels and "L27(2^1 3^12)" not in labels
    assert "L36(2^11 3^12)" in labels and "L36(3^23)" not in labels
    assert not any(label.startswith("L64(2^") for label in labels)
    assert "L64(2^31)" in refused_arrays()
    assert "L27" in GENERATORS and "L9" in GENERATORS and "L18" in GENERATORS


def test_verify_refuses_a_damaged_array():
    a = orthogonal_arrays()["L9(3^4)"].array.copy()
    verify(a)
    a[0, 1] = (a[0, 1] + 1) % 3
    with pytest.raises(DesignError, match="not orthogonal"):
        verify(a, "L9")


def test_oa_levels_map_to_low_centre_high():
    design = make_design(SPACE, "L27")
    for name in SPACE.names:
        f = SPACE[name]
        assert sorted(design.points[name].unique()) == pytest.approx([f.low, f.center, f.high])
        assert (design.points[name] == f.center).sum() == 9


# ------------------------------------------------------------------ column assignment


@pytest.mark.parametrize("model", [QUADRATIC, INTERACTION], ids=["quadratic-15", "interaction-21"])
def test_l27_columns_1_2_5_9_estimate_both_forms(model):
    assignment = assign_columns(orthogonal_arrays()["L27(3^13)"], model)
    assert assignment.columns == (1, 2, 5, 9)
    assert assignment.rank == model.n_terms
    design = make_design(SPACE, "L27", model=model)
    assert design.columns == (1, 2, 5, 9)
    assert diagnose_design(design.coded, model).rank == model.n_terms


def _unit_space(n_factors: int) -> DesignSpace:
    return DesignSpace(tuple(Factor(f"x{i}", -1.0, 1.0) for i in range(n_factors)))


def test_three_factors_on_l8_for_a_linear_model_are_the_full_factorial():
    """Columns 1, 2 and 3 of L8 would be the half fraction x3 = x1 x2; 1, 2 and 4 are 2^3."""
    design = make_design(_unit_space(3), "L8", model=PolynomialModel("linear", 3))
    corners = {tuple(p) for p in itertools.product((-1.0, 1.0), repeat=3)}
    assert {tuple(row) for row in design.coded} == corners


@pytest.mark.parametrize("label, n_factors, resolution", [("L8", 4, 4), ("L16(2^15)", 5, 5), ("L16(2^15)", 8, 4)])
def test_two_level_arrays_keep_main_effects_clear_of_two_factor_interactions(label, n_factors, resolution):
    """The textbook fractions (Montgomery, Design and Analysis of Experiments, ch. 8): every
    two-factor interaction column is orthogonal to every main-effect column (resolution IV
    or more), and 5 factors in 16 runs are the resolution V half fraction I = +-ABCDE."""
    design = make_design(_unit_space(n_factors), label, model=PolynomialModel("linear", n_factors))
    U = design.coded
    for i, j in itertools.combinations(range(n_factors), 2):
        np.testing.assert_allclose(U.T @ (U[:, i] * U[:, j]), 0.0, atol=1e-12)
    if resolution == 5:
        assert len(set(np.prod(U, axis=1))) == 1  # the defining word ABCDE


def test_the_alias_matrix_of_textbook_designs():
    """2^(3-1) with I = +-ABC: each main effect carries the other two's interaction with
    coefficient +-1.  On the 3^2 grid a linear fit reads each x_i^2 as 2/3 of the intercept
    (its mean on -1, 0, 1), and a quadratic fit reads x_1^2 x_2 as 2/3 of x_2
    (sum x1^2 x2^2 / sum x2^2 = 4/6), the face-centred CCD's known alias."""
    half = make_design(_unit_space(3), "L4", model=PolynomialModel("linear", 3))
    aliases = diagnose_design(half.coded, PolynomialModel("linear", 3)).aliases
    assert set(aliases) == {"x0*x1", "x0*x2", "x1*x2"}
    for pair, main in (("x0*x1", "x2"), ("x0*x2", "x1"), ("x1*x2", "x0")):
        assert list(aliases[pair]) == [main] and abs(aliases[pair][main]) == 1.0
    grid = make_design(_unit_space(2), "full-factorial", levels=3)
    linear = diagnose_design(grid.coded, PolynomialModel("linear", 2)).aliases
    assert linear == {"x0^2": {"1": pytest.approx(2 / 3, abs=1e-4)}, "x1^2": {"1": pytest.approx(2 / 3, abs=1e-4)}}
    quadratic = diagnose_design(grid.coded, PolynomialModel("quadratic", 2)).aliases
    assert quadratic == {"x0^2*x1": {"x1": pytest.approx(2 / 3, abs=1e-4)},
                         "x0*x1^2": {"x0": pytest.approx(2 / 3, abs=1e-4)}}


@pytest.mark.parametrize("label, model", [
    ("L27(3^13)", PolynomialModel("quadratic", 4)), ("L27(3^13)", PolynomialModel("interaction", 4, (0, 1, 2))),
    ("L81(3^40)", PolynomialModel("quadratic", 3)), ("L64(4^21)", PolynomialModel("quadratic", 4)),
    ("L36(2^11 3^12)", PolynomialModel("linear", 4)), ("L18(3^6 6^1)", PolynomialModel("quadratic", 4)),
])
def test_the_column_exchange_search_reaches_the_exhaustive_best(monkeypatch, label, model):
    import doeflow.doe.assign as assign

    oa = orthogonal_arrays()[label]
    exhaustive = assign_columns(oa, model)
    assert exhaustive.search == "exhaustive"
    monkeypatch.setattr(assign, "EXHAUSTIVE_LIMIT", 0)
    exchange = assign_columns(oa, model)
    assert exchange.search == "exchange" and exchange.candidates < exhaustive.candidates
    # The D-efficiency of the columns it chose, from NumPy's determinant, not the search's score.
    X = model.matrix(oa.coded(exchange.columns))
    d_eff = np.linalg.det(X.T @ X / len(X)) ** (1 / X.shape[1])
    assert exchange.rank == model.n_terms and d_eff == pytest.approx(exhaustive.d_efficiency, rel=1e-9)


def test_many_factors_on_a_wide_array_get_full_rank_columns_without_enumerating_millions():
    # 6 factors on L81(3^40): 3.8 million assignments for the quadratic, too many to score.
    oa = orthogonal_arrays()["L81(3^40)"]
    model = PolynomialModel("quadratic", 6)
    assignment = assign_columns(oa, model)
    assert assignment.search == "exchange" and assignment.candidates < 20_000
    X = model.matrix(oa.coded(assignment.columns))
    assert np.linalg.matrix_rank(X) == model.n_terms == assignment.rank and len(set(assignment.columns)) == 6


def test_columns_1_to_4_give_rank_9():
    with pytest.raises(DesignError) as info:
        make_design(SPACE, "L27", model=QUADRATIC, columns=(1, 2, 3, 4))
    assert "rank 9" in str(info.value) and "15 terms" in str(info.value)


def test_a_model_no_assignment_can_estimate_is_refused():
    with pytest.raises(DesignError) as info:
        make_design(SPACE, "L27", model=PolynomialModel("interaction", 4))  # 33 terms
    assert "33 terms" in str(info.value)
    with pytest.raises(DesignError, match="15 terms"):
        make_design(SPACE, "L9", model=QUADRATIC)  # 9 runs


def test_assignment_respects_roles_of_the_interaction_form():
    # Which factor does not interact changes the best columns' roles, not their quality.
    a = assign_columns(orthogonal_arrays()["L27(3^13)"], PolynomialModel("interaction", 4, (1, 2, 3)))
    b = assign_columns(orthogonal_arrays()["L27(3^13)"], INTERACTION)
    assert a.rank == b.rank == 21
    assert a.d_efficiency == pytest.approx(b.d_efficiency, rel=1e-9)


# ------------------------------------------------------------------ generators


@settings(max_examples=40, deadline=None)
@given(
    n=st.integers(2, 40),
    d=st.integers(1, 6),
    seed=st.integers(0, 2**31 - 1),
    criterion=st.sampled_from(["random", "center", "maximin", "centermaximin", "correlation"]),
)
def test_lhs_has_one_point_per_stratum(n, d, seed, criterion):
    space = DesignSpace(tuple(Factor(f"x{i}", 0.0, 1.0) for i in range(d)))
    if criterion == "correlation" and (d == 1 or n == 2):
        with pytest.raises(ConfigError, match="correlation needs at least 2 factors and 3 points"):
            make_design(space, "lhs", n=n, seed=seed, criterion=criterion)
        return
    design = make_design(space, "lhs", n=n, seed=seed, criterion=criterion)
    U = (design.coded + 1) / 2  # unit cube
    for j in range(d):
        strata = np.floor(np.clip(U[:, j], 0, 1 - 1e-12) * n).astype(int)
        assert sorted(strata) == list(range(n))


def test_lhsmu_criterion_is_a_latin_hypercube():
    design = make_design(SPACE, "lhs", n=20, seed=3, criterion="lhsmu")
    U = (design.coded + 1) / 2
    for j in range(4):
        assert sorted(np.floor(U[:, j] * 20).astype(int)) == list(range(20))


@pytest.mark.parametrize("n_factors, n_samples, seed", [(1, 7, 0), (2, 20, 1), (3, 31, 2), (5, 40, 3)])
def test_lhsmu_removes_the_candidates_pyDOE3_removes(n_factors, n_samples, seed):
    """pyDOE3 (the oracle) draws the same candidates and removes the same ones: its design's
    strata, floor(H n), are the argsort of the points it kept, and each stratum's values are
    the same draws (given to the factors in another order)."""
    from doeflow.doe.lhsmu import lhsmu, lhsmu_candidates

    theirs = pyDOE3.lhs(n_factors, samples=n_samples, criterion="lhsmu", seed=np.random.default_rng(seed))
    kept = lhsmu_candidates(n_factors, n_samples, np.random.default_rng(seed))
    np.testing.assert_array_equal(np.floor(theirs * n_samples).astype(int), np.argsort(kept, axis=0))
    ours = lhsmu(n_factors, n_samples, np.random.default_rng(seed))
    by_stratum = lambda H: np.sort(np.sort(H, axis=0), axis=1)  # noqa: E731  # row s: stratum s's draws
    np.testing.assert_array_equal(by_stratum(ours), by_stratum(theirs))


def test_lhsmu_keeps_each_kept_point_in_its_own_cell_and_spreads_them():
    """Deutsch and Deutsch (2012): point i takes, in every coordinate, the stratum of its rank
    among the kept candidates, so the design keeps their spread; pyDOE3 pairs the strata with
    other points (argsort for rank) and spreads no better than a random Latin hypercube."""
    from scipy.spatial.distance import pdist

    from doeflow.doe.lhsmu import lhsmu, lhsmu_candidates

    n_samples, n_factors = 30, 3
    unit = DesignSpace(tuple(Factor(f"x{i}", 0.0, 1.0) for i in range(n_factors)))
    ranks = lambda X: np.argsort(np.argsort(X, axis=0), axis=0)  # noqa: E731
    least = {"lhsmu": [], "random": []}
    for seed in range(12):
        ours = lhsmu(n_factors, n_samples, np.random.default_rng(seed))
        kept = lhsmu_candidates(n_factors, n_samples, np.random.default_rng(seed))
        np.testing.assert_array_equal(np.floor(ours * n_samples).astype(int), ranks(kept))
        plain = pyDOE3.lhs(n_factors, samples=n_samples, seed=np.random.default_rng(seed))
        studied = make_design(unit, "lhs", n=n_samples, seed=seed, criterion="lhsmu")  # what a study runs
        least["lhsmu"].append(pdist((studied.coded + 1) / 2).min())
        least["random"].append(pdist(plain).min())
    assert np.median(least["lhsmu"]) > 1.5 * np.median(least["random"])


@pytest.mark.parametrize("options, fragment", [
    ({"n": 2_000_001}, "doe.n: at most 1,000,000 points, got 2,000,001"),
    ({"n": 600_000, "criterion": "random", "replicates": 2}, "doe.replicates: 600,000 runs x 2 is 1,200,000 runs"),
    ({"n": 10_001}, "doe.criterion: maximin compares every pair of points"),
    ({"n": 2_001, "criterion": "lhsmu"}, "at most 2,000 points, got 2,001; for more use criterion = \"correlation\""),
    ({"n": 20, "criterion": "lhsmu", "iterations": 9}, "doe.iterations: does not apply to criterion 'lhsmu'"),
    ({"n": 20, "criterion": "random", "iterations": 9}, "it applies to maximin, centermaximin, correlation"),
])
def test_an_lhs_beyond_what_it_can_hold_fails_naming_the_option(options, fragment):
    with pytest.raises(ConfigError) as info:
        make_design(SPACE, "lhs", seed=1, **options)
    assert fragment in str(info.value)


GENERATOR_OPTIONS = {"lhs": {"n": 12}, "full-factorial": {"levels": 3}, "ccd": {}, "box-behnken": {}}


@pytest.mark.parametrize("kind", sorted(GENERATORS))
def test_every_generator_is_deterministic_and_within_bounds(kind):
    cls = GENERATORS[kind]
    options = dict(GENERATOR_OPTIONS.get(kind, {}))
    if issubclass(cls, OrthogonalArrayGenerator):
        options["model"] = PolynomialModel("linear", 3)
    space = DesignSpace(tuple(Factor(f"x{i}", -2.0, 5.0) for i in range(3)))
    seed = 11 if cls.seeded else None
    first = make_design(space, kind, seed=seed, **options)
    second = make_design(space, kind, seed=seed, **options)
    np.testing.assert_array_equal(first.coded, second.coded)
    assert np.all(np.abs(first.coded) <= 1 + 1e-12)
    assert space.contains(first.points).all()
    if cls.seeded:
        third = make_design(space, kind, seed=12, **options)
        assert not np.array_equal(first.coded, third.coded)


@pytest.mark.parametrize("kind", sorted(GENERATORS))
def test_every_generator_takes_added_centre_runs_and_replicates(kind):
    cls = GENERATORS.lookup(kind)
    dim = 3
    space = DesignSpace(tuple(Factor(f"x{i}", 0.0, 10.0) for i in range(dim)))
    kwargs = dict(GENERATOR_OPTIONS.get(kind, {}))
    if issubclass(cls, OrthogonalArrayGenerator):
        kwargs["model"] = PolynomialModel("linear", dim)
    plain = make_design(space, kind, **kwargs)
    more = make_design(space, kind, center=2, replicates=3, **kwargs)
    extra = 0 if cls.own_center else 2
    own = 0
    if cls.own_center:
        # The composite kinds place their own centre runs: center = 2 instead of the default 1.
        own = int(np.all(more.coded[: len(more.coded) // 3] == 0, axis=1).sum()) - int(
            np.all(plain.coded == 0, axis=1).sum())
        assert own == 1
    assert more.n_runs == 3 * (plain.n_runs + extra + own)
    block = more.coded[: more.n_runs // 3]
    assert np.array_equal(more.coded, np.tile(block, (3, 1)))
    assert np.all(np.abs(block[plain.n_runs + own:]) == 0)


def test_composite_designs():
    face = make_design(SPACE, "ccd")
    assert face.n_runs == 16 + 8 + 1
    assert np.all(np.isin(np.round(face.coded, 12), [-1.0, 0.0, 1.0]))
    inscribed = make_design(SPACE, "ccd", variant="inscribed")
    assert np.max(np.abs(inscribed.coded)) == pytest.approx(1.0)
    factorial = inscribed.coded[np.all(np.abs(inscribed.coded) > 0, axis=1)]
    assert np.allclose(np.abs(factorial), 1 / 2.0)  # rotatable alpha = 2^(4/4) = 2, scaled inside
    bb = make_design(SPACE, "box-behnken")
    assert bb.n_runs == 25 and not np.any(np.all(np.abs(bb.coded) == 1, axis=1))
    assert make_design(SPACE, "full-factorial", levels=[2, 3, 2, 2]).n_runs == 24


@pytest.mark.parametrize("n_factors, n_runs, moved", [(3, 12, 2), (4, 24, 2), (5, 40, 2), (6, 48, 3), (7, 56, 3)])
def test_box_behnken_designs_have_the_published_runs(n_factors, n_runs, moved):
    """Box and Behnken (1960), as tabled by Montgomery (Design and Analysis of Experiments,
    ch. 11) and R's rsm::bbd: 12, 24, 40, 48 and 56 runs besides the centre; each moves 2
    factors (3 for 6 and 7 factors) to +-1 with the rest at the centre; every factor is at
    each of -1, 0 and +1 equally often and the full quadratic is estimable."""
    U = make_design(_unit_space(n_factors), "box-behnken", center=2).coded
    edges = U[np.any(U != 0, axis=1)]
    assert len(edges) == n_runs and len(U) == n_runs + 2
    assert set(np.sum(edges != 0, axis=1)) == {moved}
    assert len({tuple(row) for row in edges}) == n_runs  # no run twice
    for column in edges.T:
        assert np.sum(column == 1) == np.sum(column == -1) == n_runs * moved // (2 * n_factors)
    quadratic = PolynomialModel("quadratic", n_factors)
    assert diagnose_design(U, quadratic).rank == quadratic.n_terms


@pytest.mark.parametrize("n_factors, corners", [(5, 16), (6, 32), (7, 64), (8, 64), (9, 128), (10, 128)])
def test_a_ccd_on_a_resolution_v_fraction(n_factors, corners):
    """Montgomery (Design and Analysis of Experiments, Table 8.14): the smallest resolution V
    fractions have these runs; in them no main effect or two-factor interaction column is
    correlated with another, so the full quadratic stays estimable with 2k axial runs; the
    rotatable alpha is the fourth root of the corners."""
    space = _unit_space(n_factors)
    U = make_design(space, "ccd", variant="circumscribed", fraction="resolution-v", center=2).coded
    alpha = corners ** 0.25
    cube = U[np.all(np.abs(U) == 1, axis=1)]
    axial = U[np.sum(U != 0, axis=1) == 1]
    assert len(cube) == corners and len(axial) == 2 * n_factors and len(U) == corners + 2 * n_factors + 2
    np.testing.assert_allclose(np.abs(axial[axial != 0]), alpha)
    effects = [cube[:, i] for i in range(n_factors)] + [cube[:, i] * cube[:, j]
                                                         for i, j in itertools.combinations(range(n_factors), 2)]
    gram = np.array(effects) @ np.array(effects).T
    np.testing.assert_allclose(gram, corners * np.eye(len(effects)), atol=1e-9)
    quadratic = PolynomialModel("quadratic", n_factors)
    assert diagnose_design(U, quadratic).rank == quadratic.n_terms
    full = make_design(space, "ccd", fraction="full")
    assert full.n_runs == 2 ** n_factors + 2 * n_factors + 1


def test_a_resolution_v_ccd_below_five_factors_is_the_full_one_and_beyond_ten_is_refused():
    for n_factors in (2, 3, 4):
        space = _unit_space(n_factors)
        np.testing.assert_array_equal(make_design(space, "ccd", fraction="resolution-v").coded,
                                      make_design(space, "ccd").coded)
    with pytest.raises(ConfigError, match="doe.fraction: resolution-v is tabled for 5 to 10 factors, got 11"):
        make_design(_unit_space(11), "ccd", fraction="resolution-v")
    with pytest.raises(ConfigError, match="doe.fraction: unknown value 'half'; valid: full, resolution-v"):
        make_design(_unit_space(5), "ccd", fraction="half")


@pytest.mark.parametrize("center", [1, 3])
def test_prediction_leverage_is_the_prediction_variance_and_flags_the_box_behnken_corners(center):
    # The oracle: NumPy's inverse of X'X for the full quadratic written out by hand.
    space = DesignSpace.from_bounds({"a": (0, 1), "b": (-2, 2), "c": (10, 20)})
    U = make_design(space, "box-behnken", center=center).coded

    def matrix(P):
        return np.column_stack([np.ones(len(P))] + [P[:, i] for i in range(3)] + [P[:, i] ** 2 for i in range(3)]
                               + [P[:, i] * P[:, j] for i in range(3) for j in range(i + 1, 3)])

    inverse = np.linalg.inv(matrix(U).T @ matrix(U))
    corners = np.array(list(itertools.product([-1.0, 1.0], repeat=3)))
    points = np.vstack([corners, U])
    expected = np.einsum("ij,jk,ik->i", matrix(points), inverse, matrix(points))
    leverage, largest = prediction_leverage(U, points, PolynomialModel("quadratic", 3))
    np.testing.assert_allclose(leverage, expected, rtol=1e-9)
    assert largest == pytest.approx(expected[8:].max(), rel=1e-9)
    # The design has no run at a corner: every corner lies outside the region it covers
    # (hidden extrapolation), though inside the factors' bounds.
    assert np.all(leverage[:8] > 1.3 * largest)


def test_d_efficiency_of_a_two_level_factorial_is_one():
    space = DesignSpace.from_bounds({"a": (0, 1), "b": (0, 1), "c": (0, 1)})
    d = make_design(space, "full-factorial", levels=2)
    diag = d.diagnostics(PolynomialModel("linear", 3))
    assert diag.d_efficiency == pytest.approx(1.0)
    assert diag.max_abs_correlation == pytest.approx(0.0)
    assert diag.min_distance == pytest.approx(2.0)


@pytest.mark.parametrize(
    "kind, options, fragment",
    [
        ("L27", {"n": 10}, "doe.n: does not apply to L27"),
        ("lhs", {}, "doe.n: lhs needs the number of points"),
        ("lhs", {"n": 10, "criterion": "best"}, "doe.criterion: unknown value 'best'"),
        ("ccd", {"variant": "spherical"}, "doe.variant: unknown value 'spherical'"),
        ("ccd", {"levels": 3}, "doe.levels: does not apply to ccd"),
        ("box-behnken", {"seed": 3}, "doe.seed: does not apply to box-behnken"),
        ("full-factorial", {"levels": [2, 3]}, "doe.levels: give one count or 4 counts"),
        ("L28", {}, "doe.kind: unknown value 'L28'"),
    ],
)
def test_generator_input_errors(kind, options, fragment):
    with pytest.raises(ConfigError) as info:
        make_design(SPACE, kind, **options)
    assert fragment in str(info.value)


@pytest.mark.parametrize("kind", sorted(k for k in GENERATORS if not GENERATORS[k].seeded))
def test_runs_at_the_bounds_carry_the_bounds_exactly(kind):
    # 0.05 and 0.3 are not centre -/+ half range in floating point (0.175 - 0.125 != 0.05).
    cls = GENERATORS[kind]
    options = dict(GENERATOR_OPTIONS.get(kind, {}))
    if issubclass(cls, OrthogonalArrayGenerator):
        options["model"] = PolynomialModel("linear", 3)
    space = DesignSpace(tuple(Factor(f"x{i}", 0.05, 0.3) for i in range(3)))
    design = make_design(space, kind, **options)
    points = design.points.to_numpy()
    at_low, at_high = design.coded == -1.0, design.coded == 1.0
    assert at_low.any() and at_high.any()
    assert np.all(points[at_low] == 0.05) and np.all(points[at_high] == 0.3)


# ------------------------------------------------------------------ spaces


@settings(max_examples=50, deadline=None)
@given(
    lows=st.lists(st.floats(-1e6, 1e6), min_size=1, max_size=5),
    widths=st.lists(st.floats(1e-3, 1e6), min_size=5, max_size=5),
    u=st.lists(st.floats(-1, 1), min_size=5, max_size=5),
)
def test_coded_natural_round_trip(lows, widths, u):
    space = DesignSpace(tuple(Factor(f"f{i}", lo, lo + w) for i, (lo, w) in enumerate(zip(lows, widths))))
    U = np.array([u[: space.dim]])
    X = space.to_natural(U)
    # Coding loses eps * |x| / half_range: the round trip is exact to that condition number.
    condition = (np.abs(space.lows) + np.abs(space.highs)) / space.half_ranges
    assert np.all(np.abs(space.to_coded(X) - U) <= 8 * np.finfo(float).eps * (condition + 1))
    np.testing.assert_allclose(space.to_natural(space.to_coded(X)).to_numpy(), X.to_numpy(), rtol=1e-12, atol=1e-9)


@pytest.mark.parametrize("levels", [(2, 4, 6, 8, 10, 12), (1, 2, 3, 10)], ids=["even", "uneven"])
def test_an_lhs_gives_every_level_of_a_discrete_factor_its_share_of_the_runs(levels):
    # Snapping to the nearest value gave the end levels of even ones half a share (6 of 60).
    space = DesignSpace((Factor("n", levels=levels), Factor("x", 0, 1)))
    design = make_design(space, "lhs", n=12 * len(levels), seed=4)
    counts = design.points["n"].value_counts()
    assert sorted(counts.index) == list(map(float, levels)) and set(counts) == {12}
    assert design.points["x"].nunique() == design.n_runs  # the continuous factor keeps its strata


def test_a_full_factorial_runs_every_level_of_a_discrete_factor():
    # 1, 2, 3, 10: the equally spaced 3-level grid snapped to 1, 3 and 10 and never ran 2.
    space = DesignSpace((Factor("n", levels=(1, 2, 3, 10)), Factor("x", 0, 1)))
    design = make_design(space, "full-factorial")
    assert design.n_runs == 4 * 3 and design.settings["levels"] == [4, 3]
    assert design.points["n"].value_counts().to_dict() == {1.0: 3, 2.0: 3, 3.0: 3, 10.0: 3}
    # Three levels of it where asked: the lowest, a middle one and the highest.
    assert sorted(make_design(space, "full-factorial", levels=3).points["n"].unique()) == [1.0, 3.0, 10.0]


def test_discrete_levels_snap():
    space = DesignSpace((Factor("n", 1, 5, levels=(1, 2, 3, 5)), Factor("x", 0, 1)))
    X = space.to_natural(np.array([[0.3, 0.0], [-0.95, 1.0]]))
    assert X["n"].tolist() == [3.0, 1.0]


@pytest.mark.parametrize(
    "make, fragment",
    [
        (lambda: Factor("k", 5, 5), "low: must be < high"),
        (lambda: Factor("k", 6, 5), "low: must be < high"),
        (lambda: Factor("k", float("nan"), 5), "low: must be finite"),
        (lambda: Factor("k", 0, float("inf")), "high: must be finite"),
        (lambda: Factor("2k", 0, 1), "identifier"),
        (lambda: Factor("k", 0, 1, levels=(0.5, 0.2)), "levels: must increase"),
        (lambda: Factor("k", 0, 1, levels=(0.5, 2.0)), "levels: must lie within"),
        (lambda: DesignSpace((Factor("k", 0, 1), Factor("k", 1, 2))), "duplicate factor name 'k'"),
        (lambda: DesignSpace(()), "at least one factor"),
    ],
)
def test_space_input_errors(make, fragment):
    with pytest.raises(ConfigError, match=fragment):
        make()


def test_factor_from_study_table_names_the_path():
    with pytest.raises(ConfigError, match=r"factors\.k\.lo: unknown key \(did you mean 'low'\?\)"):
        Factor.from_mapping("k", {"lo": 1, "high": 2}, "factors.k")
    with pytest.raises(ConfigError, match=r"factors\.k\.low: must be < high"):
        Factor.from_mapping("k", {"low": 3, "high": 2}, "factors.k")
    with pytest.raises(ConfigError, match=r"factors\.k\.high: required \(or give levels"):
        Factor.from_mapping("k", {"low": 3}, "factors.k")
    # A discrete factor's bounds default to its lowest and highest level.
    assert Factor.from_mapping("b", {"levels": [5, 12, 35]}, "factors.b") == Factor("b", 5.0, 35.0, levels=(5, 12, 35))
    assert Factor.from_mapping("b", {"levels": [5, 12], "high": 40}, "factors.b").high == 40.0
    with pytest.raises(ConfigError, match=r"factors\.b\.levels\[1\]: expected a number, got 'x'"):
        Factor.from_mapping("b", {"levels": [5, "x"]}, "factors.b")


def test_natural_points_are_a_dataframe_in_factor_order():
    design = make_design(SPACE, "lhs", n=5, seed=0)
    assert isinstance(design.points, pd.DataFrame)
    assert list(design.points.columns) == ["k", "c", "b", "kt"]


@pytest.mark.parametrize("shape", [(3, 2), (6000, 2), (40, 700, 2)])  # small, many points, a stack
def test_monomials_and_their_gradient_are_the_products_of_powers(shape):
    from doeflow.doe.polynomial import monomial_gradient, monomials

    rng = np.random.default_rng(7)
    U = rng.uniform(-1.5, 1.5, shape)
    powers = np.array([[0, 0], [1, 0], [0, 3], [2, 1], [4, 2]])
    expected = np.stack([U[..., 0] ** a * U[..., 1] ** b for a, b in powers], axis=-1)  # by definition
    np.testing.assert_allclose(monomials(U, powers), expected, rtol=1e-14, atol=0)
    coefficients = np.array([0.5, -1.0, 2.0, 3.0, -0.25])
    points = U.reshape(-1, 2)[:50]
    x, y = points[:, 0], points[:, 1]
    gradient = np.column_stack([-1.0 + 3.0 * 2 * x * y - 0.25 * 4 * x**3 * y**2,
                                2.0 * 3 * y**2 + 3.0 * x**2 - 0.25 * 2 * x**4 * y])  # by hand
    np.testing.assert_allclose(monomial_gradient(points, powers, coefficients), gradient, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("kind, settings, fragment", [
    ("box-behnken", {"center": 0}, r"center: must be an integer >= 1, got 0"),
    ("box-behnken", {"center": 2.5}, r"center: must be an integer >= 1, got 2\.5"),
    ("ccd", {"center": -1}, r"center: must be an integer >= 0, got -1"),
    ("ccd", {"center": True}, r"center: must be an integer >= 0, got True"),
    ("lhs", {"n": 6, "iterations": 0}, r"iterations: must be an integer >= 1, got 0"),
])
def test_generator_settings_errors_name_the_value(kind, settings, fragment):
    space = DesignSpace(tuple(Factor(name, 0.0, 1.0) for name in ("a", "b", "c")))
    with pytest.raises(ConfigError, match=fragment):
        make_design(space, kind, **settings)
