"""Shipped studies and the HTML report (including in a real browser)."""

from __future__ import annotations

import json
import re

import pytest

from doeflow.doe import DesignSpace, PolynomialModel, make_design
from doeflow.pipelines.cli import main
from doeflow.pipelines.config import load_study
from doeflow.pipelines.study import plan_designs
from doeflow.simulators import HalfCar
from tests.conftest import report_page, run_study_in, BRANIN_STUDY, ROOT, write_study

STUDIES = sorted((ROOT / "studies").glob("*.toml"))


@pytest.mark.parametrize("path", STUDIES, ids=[p.stem for p in STUDIES])
def test_every_shipped_study_validates(path, capsys):
    assert main(["validate", str(path)]) == 0
    assert "valid" in capsys.readouterr().out
    study = load_study(path)
    design, _ = plan_designs(study)
    # Enough runs for the surrogates; an adaptive study starts from 2 d + 1 and adds its own.
    least = 2 * len(study.space.factors) + 1 if study.optimizer.adaptive.enabled else 20
    assert design.n_runs >= least


def test_half_car_l27_reproduces_the_source_range_of_peak_body_displacement():
    # docs/models.md: a 0.1 m right step reproduces the source's range of peak z2
    # over its L27 runs, 0.0641 - 0.0755 m (Eq. 6-15, 6-16; Table 6-11 bounds).
    space = DesignSpace.from_bounds({"k": (20000, 28000), "c": (1000, 1400), "b": (10, 30), "kt": (60000, 80000)})
    design = make_design(space, "L27", model=PolynomialModel("interaction", 4, (0, 1, 2)))
    peaks = HalfCar().simulate_many(design.points)["peak_z2"]
    assert peaks.min() == pytest.approx(0.0641, abs=0.001)
    assert peaks.max() == pytest.approx(0.0755, abs=0.003)  # the source's column choice is unknown


@pytest.mark.slow
def test_half_car_study_end_to_end(workdir):
    assert main(["run", str(ROOT / "studies" / "half_car_roll.toml"), "--quiet", "--no-report"]) == 0
    results = json.loads((workdir / "doeflow-out" / "half_car_roll" / "results.json").read_text())
    designs = results["designs"]
    # docs/flagship.md: parallel vs base is 0.1405 -> 0.1327 rad (5.6 %), not the source's 14 %.
    assert designs["base"]["metrics"]["peak_roll"] == pytest.approx(0.1405, abs=5e-4)
    assert designs["parallel"]["improvement_vs_base"]["peak_roll"] == pytest.approx(5.6, abs=0.2)
    optimum = designs["optimal-peak_roll"]
    assert optimum["optimizer"]["success"]
    assert optimum["metrics"]["peak_roll"] < designs["source-optimum"]["metrics"]["peak_roll"]
    lo, hi = results["doe_range"]["peak_z2"]
    assert lo * 0.99 <= optimum["metrics"]["peak_z2"] <= hi * 1.01


@pytest.mark.slow
def test_adaptive_study_reaches_the_direct_optimum_with_a_tenth_of_its_simulations(workdir, capsys):
    # The reference is the other route in the same study: SLSQP on the simulator itself.
    path = ROOT / "studies" / "quarter_car_adaptive.toml"
    assert main(["run", str(path)]) == 0
    printed = capsys.readouterr().out
    out = workdir / "doeflow-out" / "quarter_car_adaptive"
    results = json.loads((out / "results.json").read_text())
    study = load_study(path)
    assert results["doe"]["n"] == 9
    for objective in study.objectives:
        name, band = objective.response, objective.constraints[0]
        adaptive, direct = results["designs"][f"adaptive-{name}"], results["designs"][f"direct-{name}"]
        spent = adaptive["optimizer"]["n_simulations"]
        assert adaptive["optimizer"]["success"] and 1 <= spent <= study.optimizer.adaptive.budget
        stroke = adaptive["metrics"]["rms_suspension_deflection"]
        assert band.lower <= stroke <= band.upper  # feasible on the simulator
        low, high = results["doe_range"][name]
        assert adaptive["metrics"][name] <= direct["metrics"][name] + 0.01 * (high - low)
        assert direct["optimizer"]["n_simulations"] >= 10 * spent
        history = results["adaptive"]["history"][name]
        assert len(history) == spent and history[-1] == pytest.approx(adaptive["metrics"][name], rel=1e-12)
        assert all(later <= earlier for earlier, later in zip(history, history[1:]))
    assert (out / "figures" / "adaptive_history.png").exists()
    assert "<summary>Refinement:" not in (out / "report.html").read_text()  # refinement is off here
    assert "% of range (refinement off)" in printed  # the surrogate optima's error stands as it is
    # 9 runs leave the GPs flat along some factors: one line says so, not one per response.
    assert len([w for w in results["warnings"] if "length scale" in w and "upper bound" in w]) <= 1


@pytest.fixture(scope="module")
def branin_run(tmp_path_factory):
    text = BRANIN_STUDY.replace('[optimizer]', '[alpha_sweep]\nobjectives = ["branin", "distance"]\nalphas = 5\n\n'
                                '[objectives.distance]\n\n[optimizer]')
    return run_study_in(tmp_path_factory.mktemp("report"), text, "branin")


def test_report_holds_every_design_and_the_run(branin_run):
    _, out, results = branin_run
    html = (out / "report.html").read_text()
    assert results["mlflow"]["run_id"] in html
    for name in results["designs"]:
        assert f"<td>{name}</td>" in html
    # Self-contained: figures are embedded, nothing is fetched.
    assert "data:image/png;base64," in html
    assert not re.search(r'src="(?!data:)', html)
    assert (out / "figures" / "parity.png").exists()
    assert "<summary>Refinement:" in html  # the refinement's iterations, where it is on


def test_report_rebuilds_from_mlflow_artifacts_alone(branin_run, monkeypatch, capsys):
    folder, out, results = branin_run
    monkeypatch.chdir(folder)
    original = (out / "report.html").read_text()
    aside = folder / "moved-aside"
    out.rename(aside)  # only the store is left (restored for the other tests afterwards)
    try:
        assert main(["report", results["mlflow"]["run_id"], "--out", "rebuilt"]) == 0
    finally:
        aside.rename(out)
    rebuilt = (folder / "rebuilt" / "report.html").read_text()

    def tables(text: str) -> list[str]:
        return re.findall(r'<table id="[a-z-]+">.*?</table>', text, flags=re.S)

    assert tables(rebuilt) == tables(original)
    assert main(["report", "no-such-run", "--out", "x"]) == 2
    # A folder without results.json is not taken for a run id (and opens no store).
    (folder / "not-a-study").mkdir()
    before = {p.name for p in folder.iterdir()}
    capsys.readouterr()
    assert main(["report", "not-a-study"]) == 2
    assert "FOLDER: not-a-study holds no results.json" in capsys.readouterr().err
    assert {p.name for p in folder.iterdir()} == before


def test_browser_renders_the_report(branin_run):
    _, out, results = branin_run
    with report_page(out / "report.html") as (page, errors):
        assert page.title().startswith("branin")
        assert page.inner_text("#run-id") == results["mlflow"]["run_id"]
        rows = page.locator("#design-table tbody tr")
        assert rows.count() == len(results["designs"])
        widths = page.eval_on_selector_all("img", "els => els.map(e => e.naturalWidth)")
        assert widths and all(w > 100 for w in widths)
        assert page.locator("#sweep-table tbody tr").count() == len(results["alpha_sweep"])
        page.click("a[href='#surrogates']")
        assert page.evaluate("location.hash") == "#surrogates"
        page.click("#doe-runs > summary")
        assert page.locator("#doe-table").is_visible()
        page.screenshot(path=str(out / "screenshot.png"), full_page=True)
    assert not errors, errors


@pytest.mark.slow
def test_the_branin_example_finds_the_known_minimum_without_pythonpath(tmp_path):
    # Run from another folder with no PYTHONPATH: the study file's folder is on the import
    # path for its python: model.  Known answer (Dixon and Szegő): 0.397887 at (pi, 2.275).
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "MLFLOW_TRACKING_URI")}
    env["MLFLOW_DISABLE_TELEMETRY"] = "true"
    done = subprocess.run([sys.executable, "-m", "doeflow.pipelines.cli", "run", str(ROOT / "studies" / "branin.toml"),
                           "--no-report"], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    assert "from the store" not in done.stdout  # a first run has nothing in the store
    results = json.loads((tmp_path / "doeflow-out" / "branin" / "results.json").read_text())
    optimum, direct = results["designs"]["optimal-branin"], results["designs"]["direct-branin"]
    assert optimum["metrics"]["branin"] == pytest.approx(0.397887, abs=1e-3)
    assert direct["metrics"]["branin"] == pytest.approx(0.397887, abs=1e-4)
    assert optimum["params"]["x1"] == pytest.approx(3.14159, abs=0.05)


def test_run_overwrite_replaces_an_earlier_run(workdir, capsys):
    study = write_study(workdir, BRANIN_STUDY.replace("[optimizer.direct]\nmaxiter = 60", "[optimizer.direct]\nenabled = false\nmaxiter = 60"))
    assert main(["run", str(study), "--quiet", "--no-report"]) == 0
    first = json.loads((workdir / "doeflow-out" / "branin" / "results.json").read_text())["mlflow"]["run_id"]
    assert main(["run", str(study), "--quiet", "--no-report", "--overwrite"]) == 0
    second = json.loads((workdir / "doeflow-out" / "branin" / "results.json").read_text())
    assert second["mlflow"]["run_id"] != first and second["simulations"]["cached"] == 0
    assert main(["run", str(study), "--quiet", "--overwrite", "--resume"]) == 2
    assert "cannot be combined with --resume" in capsys.readouterr().err
    (workdir / "elsewhere").mkdir()
    (workdir / "elsewhere" / "notes.txt").write_text("mine")
    assert main(["run", str(study), "--quiet", "--overwrite", "--out", "elsewhere"]) == 2
    assert (workdir / "elsewhere" / "notes.txt").exists()  # never deletes a folder doeflow did not make


def test_simulate_with_a_study_fills_left_out_factors_with_mid_range_values(workdir, capsys):
    study = write_study(workdir, BRANIN_STUDY)
    assert main(["simulate", "--study", str(study), "--set", "x1=1.0", "--json"]) == 0
    payload = json.loads(capsys.readouterr().out)
    assert payload["params"]["x1"] == 1.0 and payload["params"]["x2"] == 7.5  # x2 in [0, 15]
    assert any("x2 = 7.5" in note and "middle" in note for note in payload["notes"])


@pytest.mark.slow
def test_random_road_study_h2_indices_agree_with_the_time_domain(workdir):
    assert main(["run", str(ROOT / "studies" / "quarter_car_random_road.toml"), "--quiet", "--no-report"]) == 0
    results = json.loads((workdir / "doeflow-out" / "quarter_car_random_road" / "results.json").read_text())
    designs = results["designs"]
    for name, d in designs.items():
        # One 20 s realisation of the ISO road against the exact index of its spectrum.
        assert d["metrics"]["rms_zs_acc"] == pytest.approx(d["metrics"]["h2_zs_acc"], rel=0.05), name
    assert designs["optimal-h2_zs_acc"]["improvement_vs_base"]["h2_zs_acc"] > 20
    assert designs["optimal-h2_tire_load"]["improvement_vs_base"]["h2_tire_load"] > 15
    stroke = results["doe_range"]["h2_suspension_deflection"][1]
    for name in ("optimal-h2_zs_acc", "optimal-h2_tire_load"):
        assert designs[name]["metrics"]["h2_suspension_deflection"] <= stroke * 1.01
