"""ANOVA of the polynomial surrogate against statsmodels (a test-only oracle)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from doeflow.doe import DesignSpace, make_design
from doeflow.surrogates import QuadraticSurrogate


def _rows(report):
    return {row["term"]: row for row in report.anova}


def test_anova_matches_statsmodels_type_3_on_a_ccd():
    import statsmodels.formula.api as smf
    from statsmodels.stats.anova import anova_lm

    space = DesignSpace.from_bounds({"a": (-1, 1), "b": (-1, 1), "c": (-1, 1)})
    X = make_design(space, "ccd", center=1).points
    X = pd.concat([X, make_design(space, "lhs", n=6, seed=4).points], ignore_index=True)
    rng = np.random.default_rng(0)
    y = 3 + 2 * X["a"] - X["b"] + 0.5 * X["a"] * X["c"] + 0.8 * X["b"] ** 2 + 0.3 * rng.normal(size=len(X))
    est = QuadraticSurrogate(form="quadratic", input_bounds=[[-1, 1]] * 3).fit(X, y)
    report = est.diagnose(X, y)
    rows = _rows(report)
    frame = X.assign(y=y)
    formula = "y ~ a + b + c + I(a**2) + I(b**2) + I(c**2) + a:b + a:c + b:c"
    model = smf.ols(formula, frame).fit()
    table = anova_lm(model, typ=3)
    names = {"a": "a", "b": "b", "c": "c", "I(a ** 2)": "a^2", "I(b ** 2)": "b^2", "I(c ** 2)": "c^2",
             "a:b": "a*b", "a:c": "a*c", "b:c": "b*c"}
    for theirs, ours in names.items():
        assert rows[ours]["sum_sq"] == pytest.approx(table.loc[theirs, "sum_sq"], rel=1e-8, abs=1e-12)
        assert rows[ours]["F"] == pytest.approx(table.loc[theirs, "F"], rel=1e-8)
        assert rows[ours]["p"] == pytest.approx(table.loc[theirs, "PR(>F)"], rel=1e-6, abs=1e-14)
    assert rows["Residual"]["sum_sq"] == pytest.approx(model.ssr, rel=1e-10)
    assert rows["Residual"]["df"] == model.df_resid
    assert rows["Model"]["sum_sq"] == pytest.approx(model.ess, rel=1e-10) and rows["Model"]["df"] == model.df_model
    assert rows["Model"]["F"] == pytest.approx(model.fvalue, rel=1e-8)
    assert "Type III" in report.anova_type
    assert "Lack of fit" not in rows  # no replicated points


def test_lack_of_fit_against_pure_error_on_a_replicated_design():
    import statsmodels.formula.api as smf
    from statsmodels.stats.anova import anova_lm

    space = DesignSpace.from_bounds({"a": (-1, 1), "b": (-1, 1)})
    base = make_design(space, "full-factorial", levels=3).points
    X = pd.concat([base, base.iloc[[0, 4, 4, 8]]], ignore_index=True)  # replicates: 13 runs, 9 points
    rng = np.random.default_rng(1)
    # A cubic the quadratic model cannot fit, plus noise: lack of fit is real.
    y = 1 + X["a"] + 2 * X["a"] ** 3 * X["b"] + 0.05 * rng.normal(size=len(X))
    est = QuadraticSurrogate(form="quadratic", input_bounds=[[-1, 1]] * 2).fit(X, y)
    rows = _rows(est.diagnose(X, y))
    frame = X.assign(y=y, cell=[f"{a:.3f},{b:.3f}" for a, b in zip(X["a"], X["b"])])
    reduced = smf.ols("y ~ a + b + I(a**2) + I(b**2) + a:b", frame).fit()
    cells = smf.ols("y ~ C(cell)", frame).fit()  # one mean per distinct point: pure error
    compare = anova_lm(reduced, cells)
    assert rows["Pure error"]["df"] == int(cells.df_resid) == 4
    assert rows["Pure error"]["sum_sq"] == pytest.approx(cells.ssr, rel=1e-10)
    assert rows["Lack of fit"]["df"] == int(compare.loc[1, "df_diff"]) == 3
    assert rows["Lack of fit"]["sum_sq"] == pytest.approx(compare.loc[1, "ss_diff"], rel=1e-9)
    assert rows["Lack of fit"]["F"] == pytest.approx(compare.loc[1, "F"], rel=1e-8)
    assert rows["Lack of fit"]["p"] == pytest.approx(compare.loc[1, "Pr(>F)"], rel=1e-6)
