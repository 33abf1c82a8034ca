"""The shape of the project: one namespace, the layering, module sizes, the config schema,
the registries as plug-in points, and stage-level resume."""

from __future__ import annotations

import ast
import json
import shutil
import subprocess
import sys
import tomllib
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from sklearn.base import BaseEstimator, RegressorMixin
from sklearn.linear_model import LinearRegression
from sklearn.utils.validation import check_is_fitted, validate_data

from doeflow.errors import ConfigError
from doeflow.pipelines.cli import main
from doeflow.pipelines.config import load_study, parse_study
from doeflow.pipelines.schema import StudyFile
from doeflow.pipelines.study import RunOptions, run_study
from doeflow.pipelines.tracking import MemoryTracker
from doeflow.schema import json_schema, markdown_table
from doeflow.surrogates import SURROGATES, Surrogate, SurrogateDiagnostics
from doeflow.surrogates.diagnostics import fit_statistics
from doeflow.validation import setting
from tests.conftest import BRANIN_STUDY, ROOT, write_study

#: Repository folder -> layer, in import order (a layer imports only those before it).
LAYERS = {"core": 0, "doe": 1, "simulators": 2, "surrogates": 3, "optimizers": 4, "reports": 5, "pipelines": 6}
SUBPACKAGES = {"doe", "simulators", "surrogates", "optimizers", "reports", "pipelines"}
BASE_MODULES = {p.stem for p in (ROOT / "core").glob("*.py")}


def _imports(path: Path) -> list[tuple[int, str]]:
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.append((node.lineno, node.module))
            if node.module == "doeflow":
                out += [(node.lineno, f"doeflow.{alias.name}") for alias in node.names]
    return out


def _layer_of(module: str) -> int | None:
    parts = module.split(".")
    if parts[0] != "doeflow":
        return None
    if len(parts) == 1 or parts[1] in BASE_MODULES or parts[1] == "__version__":
        return 0
    return LAYERS.get(parts[1])


def test_every_import_follows_the_layering():
    problems = []
    for folder, layer in LAYERS.items():
        for path in (ROOT / folder).rglob("*.py"):
            for line, module in _imports(path):
                first = module.split(".")[0]
                if first in SUBPACKAGES or first == "core":
                    problems.append(f"{path.relative_to(ROOT)}:{line} imports {module} (use doeflow.{module})")
                target = _layer_of(module)
                if target is not None and target > layer:
                    problems.append(f"{path.relative_to(ROOT)}:{line} imports {module}, a later layer")
    assert not problems, "\n".join(problems)


def test_tests_and_benchmarks_import_only_through_doeflow():
    problems = []
    for folder in ("tests", "benchmarks"):
        for path in (ROOT / folder).rglob("*.py"):
            for line, module in _imports(path):
                if module.split(".")[0] in SUBPACKAGES | {"core"}:
                    problems.append(f"{path.relative_to(ROOT)}:{line} imports {module}")
    assert not problems, "\n".join(problems)


def test_no_module_outside_tests_is_longer_than_500_lines():
    long = []
    for folder in list(LAYERS) + ["benchmarks"]:
        for path in (ROOT / folder).rglob("*.py"):
            n = len(path.read_text(encoding="utf-8").splitlines())
            if n > 500:
                long.append(f"{path.relative_to(ROOT)}: {n} lines")
    assert not long, long


@pytest.mark.slow
def test_the_wheel_holds_one_top_level_name(tmp_path):
    done = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(tmp_path), str(ROOT)],
        capture_output=True, text=True, timeout=600,
    )
    assert done.returncode == 0, done.stderr
    wheel = next(tmp_path.glob("doeflow-*.whl"))
    names = zipfile.ZipFile(wheel).namelist()
    top = {name.split("/")[0] for name in names if not name.split("/")[0].endswith(".dist-info")}
    assert top == {"doeflow"}
    for package in SUBPACKAGES | {"pipelines/stages"}:
        assert f"doeflow/{package}/__init__.py" in names
    assert "doeflow/reports/templates/report.html" in names
    # Build artefacts must not be left in the source tree.
    shutil.rmtree(ROOT / "build", ignore_errors=True)


# ------------------------------------------------------------------ the config schema


def test_readme_study_table_is_generated_from_the_schema():
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    begin = readme.index("<!-- study-table:begin")
    start = readme.index("\n", begin) + 1
    end = readme.index("<!-- study-table:end -->")
    assert readme[start:end].strip() == markdown_table(StudyFile).strip(), (
        "the README's study-file table is stale: regenerate it with `doeflow schema --markdown`"
    )


STUDIES = sorted((ROOT / "studies").glob("*.toml"))


@pytest.mark.parametrize("path", STUDIES, ids=[p.stem for p in STUDIES])
def test_every_shipped_study_validates_against_the_json_schema(path):
    import jsonschema  # a test extra: an independent validator of the schema doeflow prints

    schema = json_schema(StudyFile)
    jsonschema.Draft202012Validator.check_schema(schema)
    jsonschema.validate(tomllib.loads(path.read_text(encoding="utf-8")), schema)


@pytest.mark.parametrize(
    "edit, where",
    [
        (lambda d: d["study"].update(colour="red"), "study.colour"),
        (lambda d: d["surrogates"]["gp"].update(kernal="rbf"), "surrogates.gp.kernal"),
        (lambda d: d["optimizer"]["refine"].update(radious=0.3), "optimizer.refine.radious"),
        (lambda d: d.update(extras={}), "extras"),
    ],
)
def test_unknown_keys_fail_the_schema_and_the_parser(edit, where):
    import jsonschema

    text = (ROOT / "studies" / "quarter_car_inerter.toml").read_text(encoding="utf-8")
    data = tomllib.loads(text)
    edit(data)
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(data, json_schema(StudyFile))
    with pytest.raises(ConfigError, match=rf"^{where.replace('.', '[.]')}: unknown key"):
        parse_study(_with_key(text, where))


def _with_key(text: str, where: str) -> str:
    """The study text with one unknown key added at ``where`` (a dotted path)."""
    section, _, key = where.rpartition(".")
    if not section:
        return text + f"\n[{key}]\nx = 1\n"
    header = f"[{section}]"
    if header in text:
        return text.replace(header, f"{header}\n{key} = 1", 1)
    return text + f"\n{header}\n{key} = 1\n"


def test_doeflow_schema_prints_the_json_schema(capsys):
    assert main(["schema"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["properties"]["doe"]["$ref"] == "#/$defs/GeneratorConfig"
    assert "lhs" in printed["$defs"]["GeneratorConfig"]["properties"]["kind"]["enum"]
    assert main(["schema", "--markdown"]) == 0
    assert "| `optimizer.refine.tolerance` | number | `0.01` |" in capsys.readouterr().out


# ------------------------------------------------------------------ registries as plug-in points


@pytest.mark.parametrize("kind", sorted(SURROGATES))
def test_every_surrogate_kind_is_built_and_diagnosed_from_its_class(kind):
    cls = SURROGATES[kind]
    rng = np.random.default_rng(0)
    X = rng.uniform(-1, 1, size=(30, 2))
    y = 1.0 + X[:, 0] - 2.0 * X[:, 1] ** 2 + 0.5 * X[:, 0] * X[:, 1]
    model = cls.from_options(cls.Options(), input_bounds=np.array([[-1.0, 1.0], [-1.0, 1.0]]), random_state=0)
    assert model.fit(X, y) is model
    report = model.diagnose(X, y, X[:5], y[:5])
    assert isinstance(report, SurrogateDiagnostics) and report.kind == kind
    assert report.r2 > 0.99  # both kinds reproduce a quadratic
    form = model.as_polynomial()
    assert (form is not None) == cls.polynomial
    if form is not None:
        from doeflow.doe.polynomial import monomials

        S = (X - form.center) / form.half_range
        np.testing.assert_allclose(monomials(S, form.powers) @ form.coefficients, model.predict(X), atol=1e-10)


@dataclass(frozen=True)
class _LinearOptions:
    """A plain linear model (a plug-in defined in a test)."""

    fit_intercept: bool = setting(True, doc="fit a constant")


class _LinearPlugin(Surrogate, RegressorMixin, BaseEstimator):
    """A surrogate kind defined outside doeflow: one class plus its registration."""

    Options = _LinearOptions

    def __init__(self, fit_intercept: bool = True):
        self.fit_intercept = fit_intercept

    @classmethod
    def from_options(cls, options, *, input_bounds, random_state=None):
        return cls(fit_intercept=options.fit_intercept)

    def fit(self, X, y):
        X, y = validate_data(self, X, y, y_numeric=True)
        self.model_ = LinearRegression(fit_intercept=self.fit_intercept).fit(X, y)
        return self

    def predict(self, X, return_std=False):
        check_is_fitted(self)
        X = validate_data(self, X, reset=False)
        return self.model_.predict(X)

    def predict_gradient(self, X):
        X = validate_data(self, X, reset=False)
        return np.tile(self.model_.coef_, (X.shape[0], 1))

    def diagnose(self, X, y, X_holdout=None, y_holdout=None):
        s = fit_statistics(self, X, y, X_holdout, y_holdout)
        return SurrogateDiagnostics(self.name, s["n"], s["r2"], float("nan"), float("nan"), s["rmse"],
                                    s["max_error"], s["n_holdout"])


@pytest.fixture
def linear_plugin():
    SURROGATES.register("plugin-linear")(_LinearPlugin)
    yield _LinearPlugin
    del SURROGATES["plugin-linear"]


PLUGIN_STUDY = BRANIN_STUDY.replace('kinds = ["gp", "quadratic"]\nuse = "gp"', 'kinds = ["plugin-linear"]').replace(
    "[objectives.branin]", "[surrogates.plugin-linear]\nfit_intercept = true\n\n[objectives.branin]").replace(
    "[optimizer.direct]\nmaxiter = 60\nn_starts = 3", "[optimizer.direct]\nenabled = false")


def test_a_registered_surrogate_runs_a_study_without_pipeline_changes(workdir, linear_plugin):
    study = load_study(write_study(workdir, PLUGIN_STUDY))
    assert study.surrogates.options("plugin-linear") == _LinearOptions(True)
    outcome = run_study(study, RunOptions(quiet=True, report=False), MemoryTracker())
    entry = outcome.results["surrogates"]["branin"]["plugin-linear"]
    assert entry["kind"] == "plugin-linear" and 0.0 <= entry["r2"] <= 1.0
    certificate = outcome.results["designs"]["optimal-branin"]["optimizer"]["certificate"]
    assert certificate["applies"] is False and "not a polynomial" in certificate["message"]
    # Its options are part of the schema, and bad ones fail naming the field.
    assert "plugin-linear" in json_schema(StudyFile)["$defs"]["SurrogatesConfig"]["properties"]
    with pytest.raises(ConfigError, match=r"surrogates\.plugin-linear\.fit_intercept: expected true or false"):
        parse_study(PLUGIN_STUDY.replace("fit_intercept = true", 'fit_intercept = "yes"'))


def test_an_unknown_surrogate_kind_lists_every_registered_one(linear_plugin):
    with pytest.raises(ConfigError, match=r"surrogates\.kinds: unknown value 'kriging'.*plugin-linear"):
        parse_study(BRANIN_STUDY.replace('kinds = ["gp", "quadratic"]', 'kinds = ["kriging"]'))


# ------------------------------------------------------------------ stage outputs and resume


def _branin_fast() -> str:
    return BRANIN_STUDY.replace("[optimizer.direct]\nmaxiter = 60\nn_starts = 3", "[optimizer.direct]\nmaxiter = 10\nn_starts = 1")


def test_a_finished_study_resumes_without_running_or_logging_anything(workdir):
    tracker = MemoryTracker()
    study = load_study(write_study(workdir, _branin_fast()))
    first = run_study(study, RunOptions(quiet=True, report=False), tracker)
    assert set(first.stages_run) >= {"simulate", "fit", "optimise", "results", "track"}
    text = (first.out_dir / "results.json").read_bytes()
    runs = {k: (r.status, dict(r.metrics)) for k, r in tracker.runs.items()}
    second = run_study(study, RunOptions(quiet=True, report=False, resume=True), tracker)
    assert second.stages_run == ()
    assert (first.out_dir / "results.json").read_bytes() == text
    assert {k: (r.status, dict(r.metrics)) for k, r in tracker.runs.items()} == runs  # no new child runs
    assert second.results == json.loads(text)
    assert "nothing was re-run" in second.summary


def test_resume_after_a_failed_stage_skips_the_finished_stages(workdir, monkeypatch):
    from doeflow.pipelines.stages.compare import CompareStage

    tracker = MemoryTracker()
    study = load_study(write_study(workdir, _branin_fast()))
    original = CompareStage.run

    def broken(self, ctx, inputs):
        raise RuntimeError("injected failure in compare")

    monkeypatch.setattr(CompareStage, "run", broken)
    with pytest.raises(RuntimeError, match="injected"):
        run_study(study, RunOptions(quiet=True, report=False), tracker)
    monkeypatch.setattr(CompareStage, "run", original)
    outcome = run_study(study, RunOptions(quiet=True, report=False, resume=True), tracker)
    assert outcome.stages_run == ("compare", "analysis", "results", "track", "publish")
    assert outcome.results["simulations"]["simulated"] > 0  # the counts of the loaded stages are kept
    parents = [r for r in tracker.runs.values() if r.parent is None]
    assert len(parents) == 1 and parents[0].status == "FINISHED"


@pytest.mark.parametrize("tracker_class", ["MlflowTracker", "MemoryTracker", "TrackingProcess"])
def test_every_tracker_implements_the_whole_tracker_protocol(tracker_class):
    import inspect

    from doeflow.pipelines import tracking, tracking_process
    from doeflow.pipelines.tracking import Tracker

    cls = getattr(tracking, tracker_class, None) or getattr(tracking_process, tracker_class)
    for name, member in inspect.getmembers(Tracker, inspect.isfunction):
        if name.startswith("_"):
            continue
        implemented = getattr(cls, name, None)
        assert callable(implemented), f"{tracker_class} lacks {name}"
        wanted = list(inspect.signature(member).parameters)
        assert list(inspect.signature(implemented).parameters) == wanted, (tracker_class, name)
