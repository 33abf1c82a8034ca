"""Adaptive infill: fewer simulations to the optimum, feasibility, batches, and a resume
that goes on mid-loop."""

from __future__ import annotations

import json
import math
import os

import numpy as np
import pandas as pd
import pytest

from doeflow.doe import DesignSpace, make_design
from doeflow.optimizers import adaptive_infill
from doeflow.pipelines.cli import main
from doeflow.reports.figures import route_costs
from doeflow.surrogates import GaussianProcessSurrogate
from tests.conftest import BRANIN_STUDY, write_study
from tests.toy_models import branin

SPACE = DesignSpace.from_bounds({"x1": (-5, 10), "x2": (0, 15)})
BOUNDS = np.array([[-5.0, 10.0], [0.0, 15.0]])
BRANIN_MIN = 0.397887  # Dixon & Szego's Branin-Hoo function: three global minima
BRANIN_RANGE = 308.0  # over the box, about max - min


def simulate(points: pd.DataFrame) -> pd.DataFrame:
    return pd.DataFrame([branin(row) for row in points.to_dict("records")])


def fit(X, Y):
    return {r: GaussianProcessSurrogate(n_restarts_optimizer=2, input_bounds=BOUNDS, random_state=0).fit(X, Y[r])
            for r in Y.columns}


@pytest.fixture(scope="module")
def start():
    X0 = make_design(SPACE, "lhs", n=8, seed=1).points
    return X0, simulate(X0)


@pytest.mark.parametrize("acquisition", ["ei", "trust-region", "hybrid"])
def test_reaches_the_branin_minimum_in_few_simulations(start, acquisition):
    X0, Y0 = start
    result = adaptive_infill(SPACE, X0, Y0, "branin", [], fit, simulate, budget=25, acquisition=acquisition,
                             tolerance=1e-6, scales={"branin": BRANIN_RANGE})
    target = BRANIN_MIN + 0.005 * BRANIN_RANGE
    history = np.array(result.history, dtype=float)
    assert len(history) == result.n_infill <= 25
    assert np.all(np.diff(history) <= 0)  # the best so far never gets worse
    reached = int(np.argmax(history <= target)) + 1 if np.any(history <= target) else None
    assert reached is not None and reached <= 20, history
    assert result.value == pytest.approx(branin(result.x)["branin"], rel=1e-12)  # a simulated value
    assert result.initial_best == pytest.approx(Y0["branin"].min())
    if acquisition == "hybrid":  # global and local rounds alternate, and the loop never stops on the box
        assert [r["local"] for r in result.rounds] == [i % 2 == 1 for i in range(len(result.rounds))]
        assert result.n_infill == 25 or "expected improvement" in result.stopped


@pytest.mark.parametrize("acquisition", ["ei", "sego"])
def test_constraints_are_met_on_the_simulator(start, acquisition):
    X0, Y0 = start
    result = adaptive_infill(SPACE, X0, Y0, "branin", [("distance", None, 4.0)], fit, simulate, budget=24, batch=3,
                             tolerance=1e-6, scales={"branin": BRANIN_RANGE, "distance": 10.0},
                             feasibility_tolerance=0.0, acquisition=acquisition)
    assert branin(result.x)["distance"] <= 4.0
    # The constrained optimum by brute force on a fine grid of the true function.
    g1, g2 = np.meshgrid(np.linspace(-5, 10, 601), np.linspace(0, 15, 601))
    values = np.array([[branin({"x1": a, "x2": b})["branin"] for a, b in zip(r1, r2)] for r1, r2 in zip(g1, g2)])
    distance = np.hypot(g1 - 2.5, g2 - 7.5)
    best = values[distance <= 4.0].min()
    assert result.value <= best + 0.01 * BRANIN_RANGE
    # Batches of three: every round's points apart, none repeated.
    assert all(r["points"] == 3 for r in result.rounds[:-1])
    U = SPACE.to_coded(result.X)
    gaps = np.sqrt(((U[:, None, :] - U[None, :, :]) ** 2).sum(axis=2)) + np.eye(len(U)) * 9
    assert gaps.min() > 1e-6


@pytest.mark.parametrize("acquisition", ["ei", "sego"])
def test_the_loop_goes_on_past_failed_simulations_and_steers_away_from_them(acquisition):
    # Branin fails (a NaN row) wherever x1 > 7: one of its three minima is out of reach.
    def failing(points):
        out = simulate(points)
        out.loc[points["x1"].to_numpy() > 7.0] = np.nan
        return out

    X0 = make_design(SPACE, "lhs", n=8, seed=0).points
    X0 = X0[X0["x1"] <= 7.0].reset_index(drop=True)
    result = adaptive_infill(SPACE, X0, simulate(X0), "branin", [("distance", None, 9.0)], fit, failing, budget=25,
                             tolerance=1e-6, scales={"branin": BRANIN_RANGE, "distance": 10.0},
                             acquisition=acquisition)
    infill_X, infill_Y = result.X.iloc[result.n_initial:], result.Y.iloc[result.n_initial:]
    failed = infill_Y.isna().any(axis=1).to_numpy()
    assert len(infill_X) == result.n_infill == len(result.history) == len(result.feasible)  # failures count
    assert (failed == (infill_X["x1"].to_numpy() > 7.0)).all()
    # Seen at the worst value simulated, a failure repels: few of the infill points fail.
    assert 1 <= failed.sum() <= 3
    assert list(result.feasible) == list(~failed & (infill_Y["distance"].fillna(np.inf).to_numpy() <= 9.0))
    assert result.x["x1"] <= 7.0 and result.value <= BRANIN_MIN + 0.005 * BRANIN_RANGE
    assert result.value == pytest.approx(branin(result.x)["branin"], rel=1e-12)


@pytest.mark.parametrize("acquisition", ["ei", "lcb"])
def test_the_infill_does_not_depend_on_the_objectives_units(start, acquisition):
    # The same study with the objective in units 2**20 times larger (metres against
    # micrometres; a power of two scales every float exactly): the same points, the same
    # result.  An acquisition polished in the objective's own units stalls when the response
    # is small (an expected improvement of 1e-5 has a gradient below L-BFGS-B's tolerance).
    X0, Y0 = start
    small = 2.0 ** -20

    def simulate_small(points):
        return simulate(points).assign(branin=lambda frame: frame["branin"] * small)

    runs = [adaptive_infill(SPACE, X0, Y0.assign(branin=Y0["branin"] * factor), "branin", [], fit, function,
                            budget=6, acquisition=acquisition, tolerance=1e-9, scales={"branin": BRANIN_RANGE * factor})
            for factor, function in ((1.0, simulate), (small, simulate_small))]
    np.testing.assert_allclose(SPACE.to_coded(runs[1].X), SPACE.to_coded(runs[0].X), rtol=0, atol=1e-6)
    assert runs[1].value == pytest.approx(runs[0].value * small, rel=1e-9)
    assert runs[0].n_infill == runs[1].n_infill == 6


def test_a_maximised_objective_is_the_minimised_one_in_its_own_units(start):
    # max -branin is min branin: the same points, and every value the loop reports (its
    # result, its history, each round's best) is -branin's.
    X0, Y0 = start

    def simulate_negated(points):
        return simulate(points).assign(branin=lambda frame: -frame["branin"])

    low = adaptive_infill(SPACE, X0, Y0, "branin", [], fit, simulate, budget=5, scales={"branin": BRANIN_RANGE})
    high = adaptive_infill(SPACE, X0, Y0.assign(branin=-Y0["branin"]), "branin", [], fit, simulate_negated,
                           sense="max", budget=5, scales={"branin": BRANIN_RANGE})
    np.testing.assert_allclose(SPACE.to_coded(high.X), SPACE.to_coded(low.X), rtol=0, atol=1e-6)
    assert high.value == pytest.approx(-low.value, rel=1e-12) and high.initial_best == pytest.approx(-low.initial_best)
    assert high.history == pytest.approx([-h for h in low.history], rel=1e-12)
    assert high.value == pytest.approx(float(np.max(-simulate(high.X)["branin"])), rel=1e-12)
    # A round's best is the best feasible value after it, as the history is.
    ends = np.cumsum([r["points"] for r in high.rounds]) - 1
    assert [r["best"] for r in high.rounds] == pytest.approx([high.history[i] for i in ends], rel=1e-12)


# A bowl whose x3 effect is small next to x1's and x2's: maximum likelihood gives x3 a long
# length scale, and the expected improvement collapses before the minimum (0 at (0.8, 0, 0.4)).
WEAK_SPACE = DesignSpace.from_bounds({"x1": (0, 1), "x2": (0, 1), "x3": (0, 1)})
WEAK_RANGE = 4 * 0.8**2 + 0.3 + 0.05 * 0.6**2  # max - min over the box


def weak_bowl(points: pd.DataFrame) -> pd.DataFrame:
    x1, x2, x3 = (points[n].to_numpy(dtype=float) for n in ("x1", "x2", "x3"))
    return pd.DataFrame({"f": 4 * (x1 - 0.8) ** 2 + 0.3 * x2**2 + 0.05 * (x3 - 0.4) ** 2})


def fit_weak(X, Y):
    return {"f": GaussianProcessSurrogate(n_restarts_optimizer=1, input_bounds=np.array([[0.0, 1.0]] * 3),
                                          random_state=0).fit(X, Y["f"])}


@pytest.mark.parametrize("seed", [0, 3])
def test_a_collapsed_expected_improvement_is_checked_on_capped_length_scales(seed):
    X0 = make_design(WEAK_SPACE, "lhs", n=6, seed=seed).points
    runs = {cap: adaptive_infill(WEAK_SPACE, X0, weak_bowl(X0), "f", [], fit_weak, weak_bowl, budget=30,
                                 tolerance=1e-3, scales={"f": WEAK_RANGE}, length_scale_cap=cap)
            for cap in (None, 2.0)}
    for run in runs.values():
        assert "expected improvement below" in run.stopped
        assert run.value == pytest.approx(float(weak_bowl(pd.DataFrame([run.x]))["f"][0]), rel=1e-12)
    # Without the check the loop believes its model and stops more than 0.2 % of the range
    # above the minimum; with it the capped GP keeps it going to within 0.1 %.
    assert not any(r["capped"] for r in runs[None].rounds)
    assert runs[None].value > 0.002 * WEAK_RANGE
    assert any(r["capped"] for r in runs[2.0].rounds)
    assert runs[2.0].value < 0.001 * WEAK_RANGE
    assert runs[2.0].n_infill > runs[None].n_infill


class _Known:
    """A model with a given mean and standard deviation in ``x``: what a GP sure of itself predicts."""

    def __init__(self, mean, std):
        self.mean, self.std = mean, std

    def predict(self, X, return_std=False):
        x = X["x"].to_numpy(dtype=float)
        return (self.mean(x), self.std(x)) if return_std else self.mean(x)


def _one_round_on_known(g_mean, g_std, g_scale: float, **options):
    """One round of the loop on f = x over [0, 1] (best so far 0.5 at x = 0.5) with a constraint
    g <= 0 whose GP predicts ``g_mean``, ``g_std``; every simulated point is feasible."""
    space = DesignSpace.from_bounds({"x": (0.0, 1.0)})
    models = {"f": _Known(lambda x: x, lambda x: np.full_like(x, 1e-9)), "g": _Known(g_mean, g_std)}
    X0, Y0 = pd.DataFrame({"x": [0.5, 0.9]}), pd.DataFrame({"f": [0.5, 0.9], "g": [-1.0, -1.0]})

    def simulate_known(points):
        return pd.DataFrame({"f": points["x"].to_numpy(), "g": -np.ones(len(points))})

    return adaptive_infill(space, X0, Y0, "f", [("g", None, 0.0)], lambda X, Y: models, simulate_known, budget=1,
                           scales={"f": 1.0, "g": g_scale}, **options)


def test_sego_looks_past_constraint_means_it_is_sure_of():
    # f = x; the constraint's GP is sure that g = -1 on x >= 0.5 and unsure (g ~ N(1, 2^2)) below.
    # SEGO's EI, gated by the constraint means, is nothing on x >= 0.5 (f_best = 0.5 there);
    # EI x feasibility peaks at x = 0: (0.5 - 0) * P(g <= 0) = 0.5 * Phi(-1/2).
    from scipy.stats import norm

    result = _one_round_on_known(lambda x: np.where(x < 0.5, 1.0, -1.0), lambda x: np.where(x < 0.5, 2.0, 1e-9), 2.0,
                                 acquisition="sego", tolerance=1e-12)
    (round_,) = result.rounds
    assert round_["fallback"] is True
    assert result.x["x"] < 0.01
    assert round_["acquisition"] == pytest.approx(0.5 * norm.cdf(-0.5), rel=0.02)


@pytest.mark.parametrize("acquisition, floor", [("sego", 0.0), ("sego", 1e-2), ("sego", 5e-2), ("ei", 5e-2)])
def test_sego_sd_floor_keeps_a_sure_boundary_worth_crossing(acquisition, floor):
    # f = x; the constraint's GP is sure (sd 1e-9) that g = 0.005 on x < 0.5 (infeasible by half a
    # percent of its range 1) and -1 on x >= 0.5, where f_best = 0.5.  SEGO's gated EI is nothing,
    # and so is its fallback's EI x feasibility on GPs it trusts: the loop stops.  With their sd at
    # least floor * range, feasibility below x = 0.5 is Phi(-0.005 / floor), and the fallback's
    # EI x feasibility peaks at x = 0: 0.5 * Phi(-0.005 / floor).  "ei" never floors the sd.
    from scipy.stats import norm

    result = _one_round_on_known(lambda x: np.where(x < 0.5, 0.005, -1.0), lambda x: np.full_like(x, 1e-9), 1.0,
                                 acquisition=acquisition, tolerance=1e-6, sego_sd_floor=floor)
    if floor == 0.0 or acquisition == "ei":
        assert result.n_infill == 0 and "expected improvement below" in result.stopped
        return
    (round_,) = result.rounds
    assert round_["fallback"] is True
    assert result.x["x"] < 0.01
    assert round_["acquisition"] == pytest.approx(0.5 * norm.cdf(-0.005 / floor), rel=0.02)


def test_sego_sd_floor_must_not_be_negative():
    space = DesignSpace.from_bounds({"x": (0.0, 1.0)})
    X0, Y0 = pd.DataFrame({"x": [0.5]}), pd.DataFrame({"f": [0.5]})
    with pytest.raises(ValueError, match="sego_sd_floor"):
        adaptive_infill(space, X0, Y0, "f", [], lambda X, Y: {}, lambda p: p, budget=1, sego_sd_floor=-0.1)


def test_the_study_options_document_the_loop_defaults():
    # [optimizer.adaptive] and adaptive_infill are written in two places (the schema does not
    # import the optimisers: `doeflow validate` would pay their 0.4 s of scikit-learn import):
    # their defaults, and the collapse threshold the doc quotes, agree.
    import dataclasses
    import inspect

    from doeflow.pipelines.schema import AdaptiveConfig

    keywords = inspect.signature(adaptive_infill).parameters
    # enabled, kernel and prior are the stage's (it runs the loop, and fits its GPs).
    fields = {f.name: f for f in dataclasses.fields(AdaptiveConfig) if f.name not in ("enabled", "kernel", "prior")}
    assert fields and set(fields) <= set(keywords)
    for name, f in fields.items():
        assert f.default == keywords[name].default, name
    assert f"max(tolerance, {keywords['collapse'].default:g})" in fields["length_scale_cap"].metadata["doc"]


def test_the_capped_refit_keeps_every_length_scale_within_the_cap():
    from doeflow.optimizers.adaptive import _capped

    X = make_design(WEAK_SPACE, "lhs", n=12, seed=2).points
    y = weak_bowl(X)["f"]
    model = fit_weak(X, pd.DataFrame({"f": y}))["f"]
    cap = 0.5 * float(np.max(model.length_scales_))
    capped = _capped(model, X, y, cap)
    assert np.all(capped.length_scales_ <= cap * (1 + 1e-9))
    assert capped.get_params()["length_scale_bounds"][1] == cap and model.length_scale_bounds == (1e-2, 1e2)
    # A model already within the cap is not refitted (the same model would come back).
    assert _capped(model, X, y, float(np.max(model.length_scales_))) is None
    # A model fitted on a subset (max_points) is refitted on the same rows.
    more = make_design(WEAK_SPACE, "lhs", n=30, seed=4).points
    subset = GaussianProcessSurrogate(n_restarts_optimizer=1, input_bounds=np.array([[0.0, 1.0]] * 3),
                                      random_state=5, max_points=12).fit(more, weak_bowl(more)["f"])
    capped = _capped(subset, more, weak_bowl(more)["f"], 0.5 * float(np.max(subset.length_scales_)))
    assert len(subset.training_rows_) == 12
    np.testing.assert_array_equal(capped.training_rows_, subset.training_rows_)
    np.testing.assert_array_equal(capped.gpr_.X_train_, subset.gpr_.X_train_)


class _FrameOnly:
    """A model seen only through ``predict`` (frames, with scikit-learn's input validation)."""

    def __init__(self, model):
        self.model = model

    def predict(self, X, return_std=False):
        return self.model.predict(X, return_std=return_std)


@pytest.mark.parametrize("levels", [None, (-5.0, -1.0, 2.5, 7.0, 10.0)], ids=["continuous", "levels"])
@pytest.mark.parametrize("acquisition", ["ei", "lcb", "sego"])
def test_the_acquisition_is_the_same_from_arrays_as_from_frames(start, levels, acquisition):
    from doeflow.doe import Factor
    from doeflow.optimizers.acquisition import Scorer

    space = DesignSpace((Factor("x1", -5, 10, levels=levels), Factor("x2", 0, 15)))
    X0, Y0 = start
    models = fit(X0, Y0)
    U = np.random.default_rng(3).uniform(-1.2, 1.2, size=(64, 2))  # also outside the box: clipped
    scores = {}
    for label, seen in (("arrays", models), ("frames", {r: _FrameOnly(m) for r, m in models.items()})):
        scorer = Scorer(space, seen, "branin", (("distance", None, 6.0),), {"branin": 300.0, "distance": 10.0},
                        1.0, 300.0, float(Y0["branin"].min()), acquisition, 2.0, 0.01)
        scores[label] = (*scorer.terms(U), scorer.margins(U), scorer.score(U, gate=True, sego=acquisition == "sego"))
    # The same numbers to the last bit: the loop's choices do not depend on the path.
    for from_arrays, from_frames in zip(scores["arrays"], scores["frames"]):
        np.testing.assert_array_equal(from_arrays, from_frames)
    # ... at the points the simulator would see: within the box, on the levels.
    seen_points = space.to_coded(space.to_natural(np.clip(U, -1, 1)))
    mu_seen = Scorer(space, models, "branin", (), {}, 1.0, 300.0, None, acquisition, 2.0).terms(seen_points)[0]
    np.testing.assert_allclose(scores["arrays"][0], mu_seen, rtol=1e-12)


ADAPTIVE_STUDY = BRANIN_STUDY.replace("tests.toy_models:branin", "tests.toy_models:counting_branin").replace(
    'n = 40\ncriterion = "maximin"', 'n = 10\ncriterion = "maximin"').replace(
    "[optimizer.direct]\nmaxiter = 60\nn_starts = 3", "[optimizer.adaptive]\nenabled = true\nbudget = 8\nbatch = 2\n"
    "tolerance = 1e-9\n\n[optimizer.direct]\nenabled = false").replace("max_iter = 2", "max_iter = 0")


def test_a_study_killed_mid_loop_resumes_without_repeating_a_simulation(workdir, monkeypatch, capsys):
    log = workdir / "calls.jsonl"
    monkeypatch.setenv("DOEFLOW_TEST_LOG", str(log))
    study = write_study(workdir, ADAPTIVE_STUDY)
    # 10 DOE + 10 hold-out runs, the optimum's confirmation, then crash inside the loop.
    monkeypatch.setenv("DOEFLOW_TEST_CRASH_AFTER", "25")
    assert main(["run", str(study), "--quiet", "--no-report"]) != 0
    before = log.read_text().splitlines()
    assert len(before) == 25
    monkeypatch.delenv("DOEFLOW_TEST_CRASH_AFTER")
    capsys.readouterr()
    assert main(["run", str(study), "--no-report", "--resume"]) == 0
    calls = log.read_text().splitlines()
    # The summary tells this run's work from the earlier attempt's: the 21 points before the
    # loop came with their stages; the loop's 3 finished points came from the store.
    assert (f"resumed: simulate, fit, optimise restored from the earlier attempt; this run simulated "
            f"{len(calls) - len(before)} and took {len(before) - 1 - 21} from the store") in capsys.readouterr().out
    # Only the point the crash interrupted runs again; every finished one came from the store.
    repeated = [c for c in set(calls) if calls.count(c) > 1]
    assert repeated == [before[-1]] and calls.count(before[-1]) == 2
    results = json.loads((workdir / "doeflow-out" / "branin" / "results.json").read_text())
    design = results["designs"]["adaptive-branin"]
    history = results["adaptive"]["history"]["branin"]
    assert len(history) == design["optimizer"]["n_simulations"] == 8
    assert design["metrics"]["branin"] == pytest.approx(min(h for h in history if h is not None))
    assert design["metrics"]["branin"] == pytest.approx(branin(design["params"])["branin"], rel=1e-12)
    assert len(set(calls)) == 10 + 10 + 1 + 8  # every infill point simulated once, across both attempts
    assert math.isfinite(results["adaptive"]["objectives"]["branin"]["value"])
    # The report's routes: the loop starts after the DOE and hold-out (it does not use the
    # surrogate optimum); the surrogate route adds its confirmation run (no refinement here).
    route = route_costs(results)["branin"]
    assert [n for n, _ in route["adaptive"]] == list(range(20, 29))
    assert route["surrogate"] == (21, pytest.approx(results["designs"]["optimal-branin"]["metrics"]["branin"]))
    assert route["direct"] is None
    # MLflow charts the same steps: the best feasible value against the simulations so far.
    from mlflow.tracking import MlflowClient

    client = MlflowClient(tracking_uri=f"sqlite:///{workdir / 'mlflow.db'}")
    logged = client.get_metric_history(results["mlflow"]["run_id"], "adaptive.branin.best_feasible")
    expected = [(n, v) for n, v in route["adaptive"] if v is not None]
    assert [(m.step, m.value) for m in sorted(logged, key=lambda m: m.step)] == expected
    assert expected[-1] == (28, pytest.approx(design["metrics"]["branin"]))
    # adaptive.csv: every infill point once, in order, checked against the function itself.
    table = pd.read_csv(workdir / "doeflow-out" / "branin" / "adaptive.csv")
    assert list(table.columns) == ["objective", "step", "round", "x1", "x2", "branin", "distance", "feasible",
                                   "best_feasible"]
    assert table["step"].tolist() == list(range(21, 29)) and table["round"].tolist() == [1, 1, 2, 2, 3, 3, 4, 4]
    assert len(table) == len(set(calls)) - 21 and (table["objective"] == "branin").all()
    for row in table.to_dict("records"):
        truth = branin(row)
        assert row["branin"] == pytest.approx(truth["branin"], rel=1e-12)
        assert row["feasible"] == (truth["distance"] <= 9.0)
    running, best = results["adaptive"]["objectives"]["branin"]["initial_best"], []
    for value, feasible in zip(table["branin"], table["feasible"]):
        running = min(running, value) if feasible else running
        best.append(running)
    assert table["best_feasible"].tolist() == pytest.approx(best) == history
    inputs = client.get_run(results["mlflow"]["run_id"]).inputs.dataset_inputs
    assert {(d.dataset.name, d.tags[0].value) for d in inputs} >= {("adaptive", "infill"), ("doe", "training")}
    # The report draws the routes from the saved results (no simulation).
    rebuilt = workdir / "rebuilt"
    assert main(["report", str(workdir / "doeflow-out" / "branin"), "--out", str(rebuilt)]) == 0
    assert (rebuilt / "figures" / "adaptive_history.png").stat().st_size > 0
    html = (rebuilt / "report.html").read_text()
    assert 'alt="adaptive_history"' in html
    # ... with every infill point in a table of its own, as in adaptive.csv.
    infill = html.split('id="infill-table"', 1)[1].split("</table>", 1)[0]
    assert infill.count("<tr>") == 1 + len(table) and f"<td>{table['step'].iloc[-1]}</td>" in infill
    assert len(log.read_text().splitlines()) == len(calls)
    os.environ.pop("DOEFLOW_TEST_LOG", None)


def test_a_study_that_skips_failures_keeps_its_failed_infill_points_on_record(workdir):
    # tests.toy_models.flaky fails for x1 > 8 and gives NaN for x2 > 13.
    text = ADAPTIVE_STUDY.replace("toy_models:counting_branin", "toy_models:flaky").replace(
        'name = "branin"', 'name = "branin"\non_error = "skip"')
    assert main(["run", str(write_study(workdir, text)), "--quiet", "--no-report"]) == 0
    folder = workdir / "doeflow-out" / "branin"
    results = json.loads((folder / "results.json").read_text())
    table = pd.read_csv(folder / "adaptive.csv")
    failed = table["branin"].isna().to_numpy()
    assert len(table) == 8 and failed.any()
    assert (failed == ((table["x1"] > 8) | (table["x2"] > 13)).to_numpy()).all()
    assert not table.loc[failed, "feasible"].any()
    assert any(f"{failed.sum()} of 8 infill simulation(s) failed" in w for w in results["warnings"])
    best = results["designs"]["adaptive-branin"]
    assert best["metrics"]["branin"] == pytest.approx(branin(best["params"])["branin"], rel=1e-12)


def test_the_study_passes_its_length_scale_cap_to_the_loop_and_rejects_a_bad_one(workdir, monkeypatch, capsys):
    import doeflow.pipelines.stages.adaptive as stage

    seen = []

    def spy(*args, **kwargs):
        seen.append(kwargs["length_scale_cap"])
        return adaptive_infill(*args, **{**kwargs, "budget": 2})

    monkeypatch.setattr(stage, "adaptive_infill", spy)
    text = ADAPTIVE_STUDY.replace("tolerance = 1e-9\n", "tolerance = 1e-9\nlength_scale_cap = 0.75\n")
    assert main(["run", str(write_study(workdir, text)), "--quiet", "--no-report"]) == 0
    assert seen == [0.75]
    results = json.loads((workdir / "doeflow-out" / "branin" / "results.json").read_text())
    rounds = results["adaptive"]["objectives"]["branin"]["rounds"]
    assert rounds and all(isinstance(r["capped"], bool) for r in rounds)
    capsys.readouterr()
    bad = write_study(workdir, text.replace("length_scale_cap = 0.75", "length_scale_cap = 0"), name="bad.toml")
    assert main(["run", str(bad), "--quiet"]) == 2
    assert "optimizer.adaptive.length_scale_cap" in capsys.readouterr().err


@pytest.mark.parametrize("setting, labels", [("", {"matern-2.5"}), ('kernel = "rbf"\n', {"rbf"}),
                                             ('kernel = "auto"\n', {"matern-1.5", "matern-2.5", "rbf"})])
def test_the_loop_fits_its_gps_with_its_own_kernel(workdir, monkeypatch, setting, labels):
    # The study's [surrogates.gp] kernel is "auto" (its default); the loop's is Matern 5/2
    # unless [optimizer.adaptive] kernel says otherwise.
    import doeflow.pipelines.stages.adaptive as stage

    fitted = []

    def spy(space, X, Y, objective, constraints, fit, simulate, **kwargs):
        fitted.append(fit(X, Y))
        return adaptive_infill(space, X, Y, objective, constraints, fit, simulate, **{**kwargs, "budget": 1})

    monkeypatch.setattr(stage, "adaptive_infill", spy)
    text = ADAPTIVE_STUDY.replace("tolerance = 1e-9\n", "tolerance = 1e-9\n" + setting)
    assert main(["run", str(write_study(workdir, text)), "--quiet", "--no-report"]) == 0
    kernel = setting.split('"')[1] if setting else "matern"
    models = fitted[0]
    assert models and all(m.kernel == kernel for m in models.values())
    assert all(m.prior == 1.0 for m in models.values())  # [optimizer.adaptive] prior's default
    assert {m.kernel_choice_ for m in models.values()} <= labels
    if len(labels) > 1:
        assert all(len(m.kernel_scores_) == 3 for m in models.values())  # every candidate scored
    results = json.loads((workdir / "doeflow-out" / "branin" / "results.json").read_text())
    assert results["adaptive"]["objectives"]["branin"]["kernel"] == kernel
    assert results["adaptive"]["objectives"]["branin"]["prior"] == 1.0
    # The fit stage's own GP keeps the study's kernel ("auto": every candidate scored).
    assert len(results["surrogates"]["branin"]["gp"]["kernel_scores_loo_rmse"]) == 3


def test_the_loop_fits_its_gps_with_its_own_prior_and_the_fit_stage_by_maximum_likelihood(workdir, monkeypatch):
    import doeflow.pipelines.stages.adaptive as stage
    import doeflow.pipelines.stages.fit as fit_stage

    loop, fit_stage_priors = [], []
    real = fit_stage.fit_surrogate

    def spy_fit(*args, **kwargs):
        model = real(*args, **kwargs)
        fit_stage_priors.append(getattr(model, "prior", None))
        return model

    def spy(space, X, Y, objective, constraints, fit, simulate, **kwargs):
        loop.append(fit(X, Y))
        return adaptive_infill(space, X, Y, objective, constraints, fit, simulate, **{**kwargs, "budget": 1})

    monkeypatch.setattr(stage, "adaptive_infill", spy)
    monkeypatch.setattr(fit_stage, "fit_surrogate", spy_fit)
    text = ADAPTIVE_STUDY.replace("tolerance = 1e-9\n", "tolerance = 1e-9\nprior = 0.25\n")
    assert main(["run", str(write_study(workdir, text)), "--quiet", "--no-report"]) == 0
    assert loop and all(m.prior == 0.25 for m in loop[0].values())
    # The fit stage's GPs (before the loop) keep [surrogates.gp] prior's default: none.
    assert 0.0 in fit_stage_priors


def test_an_unknown_loop_kernel_is_refused_naming_the_field(workdir, capsys):
    text = ADAPTIVE_STUDY.replace("tolerance = 1e-9\n", 'tolerance = 1e-9\nkernel = "cubic"\n')
    assert main(["run", str(write_study(workdir, text)), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "optimizer.adaptive.kernel" in err and "matern" in err and "Traceback" not in err
    assert not (workdir / "doeflow-out" / "branin" / "results.json").exists()


@pytest.mark.parametrize("setting", ["prior = -1.0", "prior = nan", 'prior = "optuna"'])
def test_a_bad_loop_prior_is_refused_naming_the_field(workdir, capsys, setting):
    text = ADAPTIVE_STUDY.replace("tolerance = 1e-9\n", f"tolerance = 1e-9\n{setting}\n")
    assert main(["run", str(write_study(workdir, text)), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "optimizer.adaptive.prior" in err and "Traceback" not in err
    assert not (workdir / "doeflow-out" / "branin" / "results.json").exists()


def test_each_route_is_charged_every_simulation_it_built_on():
    # The flagship's layout: an L27 with a 20-run hold-out; the surrogate optimum after 8
    # refinement points; the direct optimisation started from it and spent 189.
    results = {
        "doe": {"n": 27}, "holdout": {"n": 20},
        "adaptive": {"history": {"rms_zs": [0.0049, None, 0.0048]},
                     "objectives": {"rms_zs": {"n_initial": 47, "initial_best": 0.0050, "acquisition": "ei"}}},
        "designs": {
            "optimal-rms_zs": {"metrics": {"rms_zs": 0.00481}, "optimizer": {"refinement": {"points_added": 8}}},
            "direct-rms_zs": {"metrics": {"rms_zs": 0.00479}, "optimizer": {"n_simulations": 189}},
        },
    }
    route = route_costs(results)["rms_zs"]
    assert route["adaptive"] == [(47, 0.0050), (48, 0.0049), (49, None), (50, 0.0048)]
    assert route["surrogate"] == (27 + 20 + 8 + 1, 0.00481)
    assert route["direct"] == (27 + 20 + 8 + 1 + 189, 0.00479)
    # Without a surrogate optimum the direct route starts from DOE points only.
    del results["designs"]["optimal-rms_zs"]
    assert route_costs(results)["rms_zs"]["direct"] == (27 + 20 + 189, 0.00479)


def test_the_loop_meets_an_equality_bound_within_the_confirmation_tolerance(workdir):
    from tests.conftest import square_study

    # min (x - 0.3)^2 + (y - 0.6)^2 with x - y = 0.1: the optimum (0.5, 0.4), of value 0.08.
    text = square_study("equality", "disc_trade", """[surrogates]
responses = ["f", "h"]
kinds = ["gp"]

[objectives.f]
constraints = [{ response = "h", lower = 0.1, upper = 0.1 }]

[optimizer.adaptive]
enabled = true
budget = 12

[optimizer.refine]
enabled = false

[optimizer.direct]
enabled = false
""")
    assert main(["run", str(write_study(workdir, text)), "--quiet", "--no-report"]) == 0
    folder = workdir / "doeflow-out" / "equality"
    results = json.loads((folder / "results.json").read_text())
    best = results["designs"]["adaptive-f"]
    assert best["metrics"], best["optimizer"]["message"]
    # h over the 3-level factorial spans [-2, 2]: 1 % of its span on each side of 0.1 (1.9
    # above it for the lower side, 2.1 below it for the upper), as a confirmation judges it.
    low, high = 0.1 - 0.019 - 1e-12, 0.1 + 0.021 + 1e-12
    assert low <= best["metrics"]["h"] <= high
    # No point of the band does better than its end nearest the unconstrained optimum.
    assert best["metrics"]["f"] >= (0.4 - 0.019) ** 2 / 2 - 1e-12
    assert best["metrics"]["f"] <= 0.08 + 0.01
    table = pd.read_csv(folder / "adaptive.csv")
    assert table["feasible"].to_numpy().sum() >= 1
    assert (table["feasible"] == table["h"].between(low, high)).all()
