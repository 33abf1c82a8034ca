"""What an engineer reads: replicated runs and lack of fit, the composite designs, poles,
response-surface contours, the frequency-response family, the baseline, the surrogate
chosen per response, the MLflow children, and the report in a browser."""

from __future__ import annotations

import json
import math
import os

import numpy as np
import pandas as pd
import pytest

from doeflow.doe import DesignSpace, make_design
from doeflow.doe.space import Factor
from doeflow.pipelines.cli import main
from doeflow.pipelines.stages.analysis import pole_summary
from doeflow.simulators import QuarterCar
from doeflow.errors import SimulationError
from tests.conftest import SMALL_STUDY, quarter_car_study, report_page, run_study_in, write_study

NOISY_STUDY = """
[study]
name = "noisy"
seed = 2

[simulator]
model = "python:tests.toy_models:noisy_cubic"

[factors]
x = { low = -1, high = 1 }
y = { low = -1, high = 1 }

[doe]
kind = "ccd"
variant = "circumscribed"  # five levels per factor: x^3 is not a quadratic on them
center = 4
replicates = 2

[surrogates]
kinds = ["quadratic"]
[surrogates.quadratic]
form = "quadratic"

[objectives.f]

[optimizer]
n_starts = 2
[optimizer.refine]
enabled = false
[optimizer.direct]
enabled = false
"""


def test_replicated_runs_are_simulated_separately_and_give_lack_of_fit(workdir):
    study = write_study(workdir, NOISY_STUDY)
    assert main(["run", str(study), "--quiet", "--no-report"]) == 0
    folder = workdir / "doeflow-out" / "noisy"
    results = json.loads((folder / "results.json").read_text())
    design = pd.read_csv(folder / "design.csv")
    # CCD in 2 factors: 4 corners + 4 axial + 4 centre runs, twice; every run simulated
    # (merged replicates would be counted as reused), plus the optimum's confirmation.
    assert len(design) == 24 and results["simulations"]["simulated"] == 24 + 1
    groups = design.groupby(["x", "y"])["f"]
    assert groups.size().max() == 8  # the centre: 4 runs in each replicate
    assert (groups.nunique() == groups.size()).all(), "replicates must be separate runs with their own noise"
    rows = {row["term"]: row for row in results["surrogates"]["f"]["quadratic"]["anova"]}
    # Pure error by hand: within-group sums of squares, (n_g - 1) degrees of freedom each.
    pure = float(((design["f"] - groups.transform("mean")) ** 2).sum())
    assert rows["Pure error"]["df"] == 24 - 9 == 15
    assert rows["Pure error"]["sum_sq"] == pytest.approx(pure, rel=1e-9)
    # 9 distinct points, 6 terms: 3 df of lack of fit; the cubic term shows (x^3 is far above the noise).
    assert rows["Lack of fit"]["df"] == 3
    assert rows["Lack of fit"]["F"] == pytest.approx(
        (rows["Lack of fit"]["sum_sq"] / 3) / (pure / 15), rel=1e-9)
    assert rows["Lack of fit"]["p"] < 1e-6


@pytest.mark.parametrize("n_factors", [2, 3, 4])
def test_circumscribed_ccd_is_rotatable(n_factors):
    space = DesignSpace(tuple(Factor(f"x{i}", -1.0, 1.0) for i in range(n_factors)))
    design = make_design(space, "ccd", variant="circumscribed", center=3)
    coded = design.coded
    alpha = (2 ** n_factors) ** 0.25  # Box & Hunter's rotatable axial distance
    radii = np.linalg.norm(coded, axis=1)
    assert np.sort(np.unique(radii.round(9)))[-1] == pytest.approx(max(alpha, math.sqrt(n_factors)))
    assert np.sum(np.isclose(np.abs(coded).max(axis=1), alpha)) == 2 * n_factors
    # Rotatable: the prediction variance of the full quadratic depends on the radius only.
    def features(x):
        cols = [np.ones(len(x))] + [x[:, i] for i in range(n_factors)]
        cols += [x[:, i] * x[:, j] for i in range(n_factors) for j in range(i, n_factors)]
        return np.column_stack(cols)

    inverse = np.linalg.inv(features(coded).T @ features(coded))
    rng = np.random.default_rng(0)
    directions = rng.normal(size=(20, n_factors))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    for radius in (0.5, 1.0, 1.3):
        F = features(radius * directions)
        variance = np.einsum("ij,jk,ik->i", F, inverse, F)
        assert np.ptp(variance) <= 1e-9 * variance.max()


@pytest.mark.parametrize("table", ["doe", "holdout"])
@pytest.mark.parametrize("command", ["run", "validate"])
def test_circumscribed_axial_points_the_model_refuses_exit_2(workdir, capsys, table, command):
    ccd = 'kind = "ccd"\nvariant = "circumscribed"'
    if table == "doe":
        text = SMALL_STUDY.replace('kind = "full-factorial"\nlevels = 3', ccd)
    else:
        text = SMALL_STUDY.replace('[holdout]\nkind = "lhs"\nn = 8', f"[holdout]\n{ccd}")
        assert ccd in text
    text = text.replace("c = { low = 600, high = 1800 }", "c = { low = 100, high = 1800 }")
    assert main([command, str(write_study(workdir, text))] + (["--quiet"] if command == "run" else [])) == 2
    err = capsys.readouterr().err
    assert f"{table}: the ccd design puts c at " in err and "beyond its bounds" in err
    assert f'{table}.variant = "inscribed"' in err
    assert not (workdir / "doeflow-out" / "small").exists()


def test_poles_match_the_characteristic_polynomial():
    car = QuarterCar(layout="base")
    p = {"ms": 60.0, "mu": 11.0, "k": 22000.0, "c": 900.0, "kt": 70000.0}
    A = car.state_space(p)[0]
    summary = pole_summary([complex(v) for v in np.linalg.eigvals(A)])
    # det(M s^2 + C s + K) of the two-mass model, multiplied out by hand.
    ms, mu, k, c, kt = (p[n] for n in ("ms", "mu", "k", "c", "kt"))
    poly = np.polysub(np.polymul([ms, c, k], [mu, c, k + kt]), np.polymul([c, k], [c, k]))
    roots = np.roots(poly)
    expected = sorted(abs(r) / (2 * np.pi) for r in roots if r.imag >= 0)
    assert [m["frequency_hz"] for m in summary["poles"]] == pytest.approx(expected, rel=1e-9)
    zeta = sorted(-r.real / abs(r) for r in roots if r.imag >= 0)
    assert sorted(m["damping_ratio"] for m in summary["poles"]) == pytest.approx(zeta, rel=1e-9)
    assert summary["stable"] and summary["verdict"].startswith("stable")
    light = pole_summary([complex(-0.05, 10.0), complex(-0.05, -10.0), complex(-3.0, 0.0)])
    assert "lightly damped" in light["verdict"] and light["least_damping_ratio"] == pytest.approx(0.005, rel=1e-3)
    assert pole_summary([complex(0.1, 2.0), complex(0.1, -2.0)])["verdict"] == "unstable"


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    text = SMALL_STUDY.replace('use = "quadratic"', 'use = "auto"').replace("alphas = 5", 'alphas = 5\nmethod = "epsilon"')
    text += '\n[report]\nbaseline = "parallel"\nfamily_levels = 4\n'
    return run_study_in(tmp_path_factory.mktemp("outputs"), text, "small")


def test_auto_surrogate_choice_and_the_named_baseline(small_run):
    _, out, results = small_run
    for response, choice in results["surrogate_choice"].items():
        rmse = {k: d["rmse_holdout"] for k, d in results["surrogates"][response].items()}
        assert choice["kind"] == min(rmse, key=rmse.get) and choice["scores"] == pytest.approx(rmse)
    for name in ("rms_zs", "rms_tire_deflection"):
        used = results["designs"][f"optimal-{name}"]["optimizer"]["surrogate"]
        assert used == results["surrogate_choice"][name]["kind"]
    assert results["baseline"] == "parallel" and list(results["designs"])[0] == "parallel"
    ref = results["designs"]["parallel"]["metrics"]
    for name, d in results["designs"].items():
        for m, value in (d.get("improvement_vs_base") or {}).items():
            assert value == pytest.approx(100 * (ref[m] - d["metrics"][m]) / abs(ref[m]), rel=1e-12)
    html = (out / "report.html").read_text()
    assert "<th>vs parallel</th>" in html and "<th>vs base</th>" not in html


def test_the_design_table_shows_each_layout_and_what_it_does_not_have(small_run):
    # The base design's strut is spring and damper: it has no inertance, and no design has
    # the series layout's k1, k2.  Which parameters a layout reads comes from its model.
    _, out, results = small_run
    designs = results["designs"]
    reads = {layout: set(QuarterCar(layout=layout).used_parameters) for layout in ("base", "parallel")}
    for name, d in designs.items():
        assert set(d.get("unused") or ()) == set(d["params"]) - reads[d["layout"]], name
    assert set(designs["base"]["unused"]) == {"b", "k1", "k2"}
    import re

    html = (out / "report.html").read_text()
    table = re.search(r'<table id="design-table">(.*?)</table>', html, re.S).group(1)
    header = re.findall(r"<th>([^<]*)</th>", table.split("</thead>")[0])
    assert header[:5] == ["design", "layout", "k [N/m]", "c [N s/m]", "b [kg]"]
    rows = {re.search(r"<td>([^<]*)</td>", row).group(1): re.findall(r"<td[^>]*>([^<]*)</td>", row)
            for row in table.split("<tbody>")[1].split("</tr>") if "<td>" in row}
    assert rows["base"][1:5] == ["base", "24000", "1200", "–"]  # b: the base strut has none
    assert rows["parallel"][1:5] == ["parallel", "24000", "1200", "20"]
    assert "A parameter its design's layout does not have is shown as –." in html


def test_the_design_table_adds_the_parameters_only_some_layouts_have():
    # A study of series struts (k1, k2) beside a base design (k): k gets a column of its own.
    from doeflow.reports import design_columns

    common = {"ms": 63.0, "mu": 12.0, "c": 1200.0, "b": 20.0, "kt": 70000.0}
    results = {
        "factors": {"k1": {}, "k2": {}, "c": {}},
        "designs": {
            "base": {"layout": "base", "params": {**common, "k": 24000.0, "k1": 48000.0, "k2": 48000.0},
                     "unused": ["b", "k1", "k2"]},
            "optimal-f": {"layout": "series", "params": {**common, "k": 24000.0, "k1": 30000.0, "k2": 60000.0},
                          "unused": ["k"]},
            "failed-f": {"layout": "series", "params": None},
        },
    }
    table = design_columns(results)
    assert table["columns"] == ["k1", "k2", "c", "b", "k"]  # ms, mu and kt are the same in every design
    assert table["cells"]["base"] == [None, None, 1200.0, None, 24000.0]
    assert table["cells"]["optimal-f"] == [30000.0, 60000.0, 1200.0, 20.0, None]
    assert table["cells"]["failed-f"] == [None] * 5
    assert table["layout"] is True and table["unused_shown"] is True
    same = {"factors": {"k": {}}, "designs": {"a": {"layout": "parallel", "params": {"k": 1.0, "ms": 63.0}}}}
    assert design_columns(same) == {"maximised": [], "columns": ["k"], "cells": {"a": [1.0]}, "layout": False,
                                    "unused_shown": False}


def test_a_maximised_response_that_improves_is_green_though_its_change_is_negative(workdir, capsys):
    # max closeness = -((x+1)^2 + y^2): the base design at x = 1 has -4, the optimum at
    # x = -1 has 0: 100 (base - value) / |base| = -100 %, a gain.  min f2 = -closeness goes
    # from 4 to 0 there: +100 %, the same gain, and both cells are green.
    from tests.conftest import square_study

    text = square_study("ring_max", "ring", """[surrogates]
responses = ["closeness", "f2"]
kinds = ["quadratic"]

[objectives.closeness]
sense = "max"

[objectives.f2]

[optimizer.direct]
enabled = false

[designs.base]
params = { x = 1.0, y = 0.0 }
""")
    assert main(["run", str(write_study(workdir, text))]) == 0
    assert "% improvement vs base; better is negative for the maximised closeness):" in capsys.readouterr().out
    out = workdir / "doeflow-out" / "ring_max"
    results = json.loads((out / "results.json").read_text())
    assert results["objectives"] == {"closeness": {"response": "closeness", "sense": "max", "constraints": []},
                                     "f2": {"response": "f2", "sense": "min", "constraints": []}}
    optimum = results["designs"]["optimal-closeness"]
    assert optimum["metrics"]["closeness"] == pytest.approx(0.0, abs=1e-9)
    assert optimum["improvement_vs_base"]["closeness"] == pytest.approx(-100.0, abs=1e-6)
    assert optimum["improvement_vs_base"]["f2"] == pytest.approx(100.0, abs=1e-6)  # f2 = -closeness
    import re

    html = (out / "report.html").read_text()
    row = re.search(r"<tr><td>optimal-closeness</td>(.*?)</tr>", html, re.S).group(1)
    cells = re.findall(r'<td class="([a-z]*)">([^<]*)</td>', row)
    assert cells == [("good", "-100.00 %"), ("good", "+100.00 %")]
    assert "negative for the maximised closeness; green is better either way" in html


def test_an_epsilon_sweep_bounds_the_second_objective(small_run):
    _, _, results = small_run
    summary = results["alpha_sweep_summary"]
    assert summary["method"] == "epsilon"
    f1, f2 = summary["objectives"]
    top, bottom = summary["nadir"][1], summary["utopia"][1]
    for p in results["alpha_sweep"]:
        if 0 < p["alpha"] < 1:
            # The bound on the surrogate the sweep ran on: f2 <= f2(opt1) - alpha (range).
            assert p["predicted"][f2] <= top - p["alpha"] * (top - bottom) + 1e-6 * (top - bottom)


def _tick_labels_apart(fig, seen: list[int]):
    """Lay ``fig`` out and draw it as the report does, and check that the x tick labels of
    every panel stand apart: by a third of their font size at least, or "20000 22000" reads
    as one number (their counts are appended to ``seen``); returns the renderer."""
    fig.tight_layout()
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    for ax in [ax for ax in fig.axes if ax.get_label() != "<colorbar>"]:
        shown = [t for t in ax.get_xticklabels() if t.get_visible() and t.get_text()]
        boxes = sorted((t.get_window_extent(renderer) for t in shown), key=lambda b: b.x0)
        if boxes:
            seen.append(len(boxes))
            least = shown[0].get_fontsize() * fig.dpi / 72 / 3
            assert all(right.x0 - left.x1 >= least for left, right in zip(boxes, boxes[1:])), [t.get_text() for t in shown]
    return renderer


@pytest.mark.parametrize("figure", ["main_effects", "interactions"])
def test_doe_panels_keep_five_digit_factor_values_apart_and_label_units(monkeypatch, figure):
    # Tertiles of a 10,000-point LHS over k in 18000-30000 N/m: the narrow panels ran
    # "20000 22000 24000" together. The units come from the simulator where the study has none.
    from doeflow.reports import analytics

    rng = np.random.default_rng(3)
    doe = pd.DataFrame({"k": rng.uniform(18000, 30000, 300), "c": rng.uniform(600, 1800, 300),
                        "b": rng.uniform(5, 35, 300), "kt": rng.uniform(50000, 90000, 300)})
    doe["rms_zs"] = 1e-6 * doe["k"] - 1e-7 * doe["kt"] + 1e-4 * np.sin(doe["c"] / 300)
    seen, labels = [], []

    def measure(fig, name, title):
        _tick_labels_apart(fig, seen)
        labels.extend(ax.get_xlabel() for ax in fig.axes)
        labels.extend(ax.get_ylabel() for ax in fig.axes)
        analytics._pyplot().close(fig)

    monkeypatch.setattr(analytics, "_render", measure)
    factors = {name: {"low": float(doe[name].min()), "high": float(doe[name].max())} for name in ("k", "c", "b", "kt")}
    getattr(analytics, figure)(doe, factors, ["rms_zs"], {"k": "N/m", "kt": "N/m", "c": "N s/m", "b": "kg",
                                                          "rms_zs": "m"})
    assert seen and min(seen) >= 2
    assert "k [N/m]" in labels and "rms_zs [m]" in labels


@pytest.mark.parametrize("low, high, corner", [(50000.0, 90000.0, (1, 1)), (18000.0, 30000.0, (1, 1)),
                                               (18000.0, 30000.0, (0, 1)), (0.5, 3.5, (1, 0)), (0.5, 3.5, (0, 0))])
def test_contour_tick_labels_never_overlap_nor_the_legend_the_optimum(monkeypatch, low, high, corner):
    # Two panels, each beside a colour bar of RMS values in metres (long tick labels), with a
    # tyre stiffness (N/m) along x.
    from doeflow.reports import figures

    xs, ys = np.linspace(low, high, 21), np.linspace(5.0, 35.0, 21)
    z = (0.0049 + 1e-3 * np.add.outer(ys / 35.0, xs / high) / 2).tolist()
    grid = {"response": "rms_tire_deflection", "sense": "min", "surrogate": "gp", "x": "kt", "y": "b",
            "x_values": xs.tolist(),
            "y_values": ys.tolist(), "z": z, "constraints": [], "doe": {"x": [low, high], "y": [5.0, 35.0]},
            "holdout": None,  # the optimum near a corner, as on a bound it would be at the legend's edge
            "optimum": {"x": low + (0.05, 0.93)[corner[0]] * (high - low), "y": 5.0 + (0.05, 0.93)[corner[1]] * 30.0}}
    seen = []

    def measure(fig, name, title):
        renderer = _tick_labels_apart(fig, seen)
        for ax in [ax for ax in fig.axes if ax.get_label() != "<colorbar>"]:
            star = ax.transData.transform((grid["optimum"]["x"], grid["optimum"]["y"]))
            assert not ax.get_legend().get_window_extent(renderer).contains(*star)
        figures._pyplot().close(fig)

    monkeypatch.setattr(figures, "_render", measure)
    figures.contours({"f": grid, "g": grid}, {"kt": "N/m", "b": "kg", "rms_tire_deflection": "m"})
    assert seen and min(seen) >= 3  # still a readable scale


@pytest.mark.parametrize("base_at, panels", [((4.4, 340.0), 2), ((3.3, 275.0), 1)])
def test_the_trade_off_plot_enlarges_a_front_the_compared_designs_squeeze(monkeypatch, base_at, panels):
    # A front over 3.1-3.2 x 265-282 (a random road's H2 indices); a base design far from it
    # leaves it a few pixels wide, one near it does not.
    from doeflow.reports import figures

    alphas = np.linspace(0.0, 1.0, 6)
    front = np.column_stack([3.1 + 0.1 * alphas, 282.0 - 17.0 * np.sqrt(alphas)])
    sweep = [{"alpha": float(t), "predicted": {"f1": x, "f2": y}, "metrics": {"f1": x + 0.002, "f2": y + 0.2}}
             for t, (x, y) in zip(alphas, front)]
    designs = {"base": {"metrics": {"f1": base_at[0], "f2": base_at[1]}},
               "optimal-f1": {"metrics": {"f1": 3.1, "f2": 282.0}}, "optimal-f2": {"metrics": {"f1": 3.2, "f2": 265.0}}}
    drawn = []
    monkeypatch.setattr(figures, "_render", lambda fig, name, title: drawn.append(fig.axes) or figures._pyplot().close(fig))
    figures.pareto(sweep, {"objectives": ["f1", "f2"]}, designs)
    (axes,) = drawn
    assert len(axes) == panels
    zoom = axes[-1]
    (x0, x1), (y0, y1) = zoom.get_xlim(), zoom.get_ylim()
    points = [(p[k]["f1"], p[k]["f2"]) for p in sweep for k in ("predicted", "metrics")]
    assert all(x0 <= x <= x1 and y0 <= y <= y1 for x, y in points)
    if panels == 2:  # the enlarged front fills its panel, and the far base design is off it
        assert not (x0 <= base_at[0] <= x1 and y0 <= base_at[1] <= y1)
        assert (x1 - x0) < 0.2 * np.ptp(axes[0].get_xlim())


def test_contours_show_the_optimum_as_the_best_feasible_point_of_the_slice(small_run):
    _, _, results = small_run
    for objective, g in results["contours"].items():
        spans = g["spans"]
        assert {g["x"], g["y"]} == set(sorted(spans, key=spans.get)[-2:])
        z = np.asarray(g["z"])
        assert z.shape == (len(g["y_values"]), len(g["x_values"]))
        feasible = np.ones_like(z, dtype=bool)
        for c in g["constraints"]:
            cz = np.asarray(c["z"])
            if c["lower"] is not None:
                feasible &= cz >= c["lower"]
            if c["upper"] is not None:
                feasible &= cz <= c["upper"]
        predicted = results["designs"][f"optimal-{objective}"]["predicted"][g["response"]]
        scale = np.ptp(z)
        assert feasible.any() and z[feasible].min() >= predicted - 1e-6 * scale
        # The grid passes through the optimum: the nearest node is close to its value.
        i = int(np.argmin(np.abs(np.asarray(g["x_values"]) - g["optimum"]["x"])))
        j = int(np.argmin(np.abs(np.asarray(g["y_values"]) - g["optimum"]["y"])))
        assert abs(z[j, i] - predicted) <= 0.05 * scale


def test_frequency_family_matches_python_control(small_run):
    import control

    from tests.test_quarter_car import source_transfer_functions

    _, out, results = small_run
    family = pd.read_csv(out / "frequency_family.csv")
    assert set(family["factor"]) == {"b"}
    assert np.allclose(sorted(family["value"].unique()), np.linspace(5, 35, 4))
    held = {**results["simulator"]["parameters"], **results["designs"]["parallel"]["params"]}
    for value, part in family.groupby("value"):
        tfs = source_transfer_functions({**held, "b": value}, "parallel")
        omega = 2 * np.pi * part["frequency_hz"].to_numpy()
        gain = np.abs(control.frequency_response(tfs["zs"], omega).complex).ravel()
        assert part["zs_gain"].to_numpy() == pytest.approx(gain, rel=1e-8)


def test_mlflow_children_share_metric_names_and_sort_designs_first(small_run):
    from mlflow.tracking import MlflowClient

    folder, _, results = small_run
    client = MlflowClient(tracking_uri=f"sqlite:///{folder / 'mlflow.db'}")
    run_id = results["mlflow"]["run_id"]
    children = client.search_runs([results["mlflow"]["experiment_id"]],
                                  filter_string=f"tags.mlflow.parentRunId = '{run_id}'")
    names = sorted(c.info.run_name for c in children)
    designs = [n for n in names if not n.startswith("α=")]
    assert names[: len(designs)] == designs and len(names) - len(designs) == len(results["alpha_sweep"])
    keys = {frozenset(c.data.metrics) for c in children}
    assert len(keys) == 1, "every child run has the same metric names"
    assert {f"improvement_pct.{r}" for r in results["responses"]} <= next(iter(keys))
    # MLflow's default order (newest first) lists the baseline first and the sweep last.
    newest_first = [c.info.run_name for c in sorted(children, key=lambda c: -c.info.start_time)]
    assert newest_first[0] == "parallel" and newest_first[-1].startswith("α=")


def test_a_child_run_costs_three_tracking_calls(tmp_path):
    from doeflow.pipelines.tracking import MlflowTracker

    tracker = MlflowTracker(f"sqlite:///{tmp_path / 'mlflow.db'}", tmp_path / "artifacts")
    tracker.check()
    parent = tracker.open("calls", "parent", {})
    calls = []
    original = tracker._call
    tracker._call = lambda what, fn, *a, **k: (calls.append(what), original(what, fn, *a, **k))[1]
    child = tracker.child(parent, "one", {f"p{i}": i for i in range(8)}, {f"m{i}": i / 3 for i in range(12)},
                          {"doeflow.role": "design"})
    assert calls == ["create_run", "log_batch", "set_terminated"]
    run = tracker.client.get_run(child)
    assert len(run.data.params) == 8 and len(run.data.metrics) == 12 and run.data.tags["doeflow.role"] == "design"
    tracker.close(parent.run_id, "FINISHED")


def test_browser_counts_the_figures_and_reads_units_in_the_headers(small_run):
    _, out, results = small_run
    with report_page(out / "report.html", viewport={"width": 900, "height": 800}) as (page, errors):
        figures = page.locator("figure")
        assert figures.count() >= 10  # + contours, frequency family over the flagship's 8
        for i in range(figures.count()):
            figure = figures.nth(i)
            assert figure.locator("figcaption").inner_text().strip()
            assert figure.locator("img").evaluate("e => e.naturalWidth * e.naturalHeight") > 100 * 100
        headers = page.locator("#design-table thead th").all_inner_texts()
        assert {"k [N/m]", "c [N s/m]", "b [kg]", "rms_zs [m]"} <= set(headers)
        assert "vs parallel" in headers
        assert page.locator("#poles-table tbody tr").count() == len(results["poles"]) >= 4
        # Wide tables scroll inside their box; the page itself does not widen.
        assert page.evaluate("document.documentElement.scrollWidth") <= 900
    assert not errors, errors


def test_a_design_whose_trace_fails_is_left_out_of_the_time_histories_not_the_study(workdir, monkeypatch):
    designs = "\n[designs.stiff]\nparams = { k = 30000, c = 1800 }\n\n[designs.soft]\nparams = { k = 18000, c = 600 }\n"
    study = write_study(workdir, quarter_car_study("traces") + designs)
    original = QuarterCar.simulate

    def simulate(self, params=None, path="params"):  # the traces' call only: points go through simulate_many
        if params and params.get("k") == 30000.0:
            raise SimulationError("the solver gave up")
        return original(self, params, path)

    monkeypatch.setattr(QuarterCar, "simulate", simulate)
    assert main(["run", str(study), "--quiet", "--no-report"]) == 0
    folder = workdir / "doeflow-out" / "traces"
    results = json.loads((folder / "results.json").read_text())
    assert results["designs"]["stiff"]["metrics"]["rms_zs"] > 0  # confirmed, kept in the study
    traces = pd.read_csv(folder / "timeseries.csv")
    assert set(traces["design"]) == {"soft", "optimal-rms_zs"}
    assert set(pd.read_csv(folder / "frequency.csv")["design"]) == {"soft", "optimal-rms_zs"}
    assert any(w.startswith("time histories: design stiff could not be simulated again for its traces "
                            "(SimulationError: the solver gave up)") for w in results["warnings"])


def test_the_traces_are_simulated_by_the_studys_workers_not_the_driver(workdir, monkeypatch):
    study = write_study(workdir, quarter_car_study("workers") + "\n[designs.stiff]\nparams = { k = 30000, c = 1800 }\n")
    driver, original = os.getpid(), QuarterCar.simulate

    def simulate(self, params=None, path="params"):  # the traces' call: a worker's process, never the driver's
        if os.getpid() == driver:
            raise SimulationError("traced in the driver")
        return original(self, params, path)

    monkeypatch.setattr(QuarterCar, "simulate", simulate)
    assert main(["run", str(study), "--quiet", "--no-report", "--executor", "process", "--workers", "2"]) == 0
    folder = workdir / "doeflow-out" / "workers"
    results = json.loads((folder / "results.json").read_text())
    traces = pd.read_csv(folder / "timeseries.csv")
    assert set(traces["design"]) == {"stiff", "optimal-rms_zs"} == set(results["designs"])
    assert not [w for w in results["warnings"] if w.startswith("time histories")]
    # The worker's histories are the model's: the stiff design's body motion against the kernel's own.
    params = {k: v for k, v in results["designs"]["stiff"]["params"].items() if k in QuarterCar().parameters}
    own = original(QuarterCar(t_end=1.5), params)  # the study's model (quarter_car_study: t_end = 1.5)
    stiff = traces[traces["design"] == "stiff"]
    step = max(1, len(own.time) // 2000)
    np.testing.assert_allclose(stiff["zs"], own.outputs["zs"][::step], rtol=0, atol=1e-12 * np.ptp(own.outputs["zs"]))


def test_a_worker_lost_while_tracing_costs_the_figures_not_the_study(workdir, monkeypatch):
    study = write_study(workdir, quarter_car_study("lost") + "\n[designs.stiff]\nparams = { k = 30000, c = 1800 }\n")
    driver = os.getpid()

    def simulate(self, params=None, path="params"):  # the traces' call, in a worker: it dies there
        if os.getpid() != driver:
            os._exit(3)
        raise SimulationError("traced in the driver")

    monkeypatch.setattr(QuarterCar, "simulate", simulate)
    assert main(["run", str(study), "--quiet", "--no-report", "--executor", "process", "--workers", "2"]) == 0
    folder = workdir / "doeflow-out" / "lost"
    results = json.loads((folder / "results.json").read_text())
    assert results["designs"]["stiff"]["metrics"]["rms_zs"] > 0  # confirmed before the traces
    assert not (folder / "timeseries.csv").exists()
    assert any(w.startswith("time histories: the executor failed (BrokenProcessPool") for w in results["warnings"]), \
        results["warnings"]


@pytest.mark.parametrize("bounded", [False, True])
def test_the_contour_caption_explains_hatching_only_where_a_constraint_is_drawn(bounded):
    from doeflow.reports import figures

    xs = ys = np.linspace(0.0, 1.0, 11)
    z = np.add.outer(ys, xs)
    bound = [{"response": "g", "z": z.tolist(), "lower": None, "upper": 1.0}] if bounded else []
    grid = {"response": "f", "sense": "min", "surrogate": "quadratic", "x": "x", "y": "y", "x_values": xs.tolist(),
            "y_values": ys.tolist(), "z": z.tolist(), "constraints": bound, "doe": {"x": [0.0, 1.0], "y": [0.0, 1.0]},
            "holdout": None, "optimum": {"x": 0.0, "y": 0.0}}
    figure = figures.contours({"f": grid})
    assert ("hatched" in figure.title) is bounded


def test_a_one_factor_study_draws_each_objectives_surrogate_along_its_factor(workdir):
    from tests.conftest import write_study
    from doeflow.pipelines.cli import main

    text = """[study]
name = "parabola"

[simulator]
model = "python:tests.toy_models:parabola"

[factors]
x = { low = 0, high = 1 }

[doe]
kind = "lhs"
n = 6

[surrogates]
kinds = ["quadratic"]

[objectives.f]
constraints = [{ response = "g", lower = 0.4 }]

[optimizer.direct]
enabled = false
"""
    assert main(["run", str(write_study(workdir, text)), "--quiet"]) == 0
    folder = workdir / "doeflow-out" / "parabola"
    results = json.loads((folder / "results.json").read_text())
    curve = results["contours"]["f"]
    assert curve["y"] is None and curve["x"] == "x"
    xs = np.asarray(curve["x_values"])
    # The quadratic is exact: the curve is the function itself, and g's the identity.
    np.testing.assert_allclose(curve["z"], (xs - 0.3) ** 2, atol=1e-9)
    (bound,) = curve["constraints"]
    np.testing.assert_allclose(bound["z"], xs, atol=1e-9)
    assert bound["lower"] == 0.4 and bound["upper"] is None
    design = pd.read_csv(folder / "design.csv")
    assert sorted(curve["doe"]["x"]) == sorted(design["x"]) and sorted(curve["doe"]["y"]) == sorted(design["f"])
    # The optimum on the bound g >= 0.4, where the surrogate gives (0.4 - 0.3)^2.
    assert curve["optimum"]["x"] == pytest.approx(0.4, abs=1e-6)
    assert curve["optimum"]["y"] == pytest.approx(0.01, abs=1e-6)
    html = (folder / "report.html").read_text()
    assert 'alt="contours"' in html
    caption = html.split('alt="contours"', 1)[1].split("</figcaption>", 1)[0]
    assert "Surrogates of the objectives along the factor" in caption and "(hatched: a constraint" in caption
