"""The MLflow view of a study, read back from the store: experiment kind and description,
unique parent names, child roles and dataset inputs."""

from __future__ import annotations

import json
import time


from doeflow.pipelines.cli import main
from tests.conftest import write_study
from tests.test_trust import BOWL_STUDY

VIEW_STUDY = BOWL_STUDY.replace('name = "bowl"', 'name = "bowl"\ndescription = "A bowl with a known optimum"').replace(
    "[optimizer.direct]\nenabled = false", "[optimizer.direct]\nmaxiter = 8\nn_starts = 1").replace(
    "[doe]", "[holdout]\nkind = \"lhs\"\nn = 5\n\n[doe]") + '''
[objectives.g]

[alpha_sweep]
objectives = ["f", "g"]
alphas = 3

[designs.base]
params = { x = 0, y = 0 }
'''


def test_the_mlflow_view_of_a_study(workdir):
    from mlflow.tracking import MlflowClient

    study = write_study(workdir, VIEW_STUDY)
    assert main(["run", str(study), "--quiet", "--no-report", "--out", "first"]) == 0
    time.sleep(1.1)  # run names carry the start time to the second
    assert main(["run", str(study), "--quiet", "--no-report", "--out", "second"]) == 0
    client = MlflowClient(f"sqlite:///{workdir / 'mlflow.db'}")
    experiment = client.get_experiment_by_name("bowl")
    assert experiment.tags["mlflow.experimentKind"] == "custom_model_development"
    assert experiment.tags["mlflow.note.content"] == "A bowl with a known optimum"
    ids = [json.loads((workdir / out / "results.json").read_text())["mlflow"]["run_id"] for out in ("first", "second")]
    parents = [client.get_run(i) for i in ids]
    names = [p.info.run_name for p in parents]
    assert len(set(names)) == 2 and all(n.startswith("bowl 20") for n in names)
    assert parents[0].data.tags["mlflow.note.content"] == "A bowl with a known optimum"
    # Headline metrics on the parent: each optimum's objective and its improvement vs base.
    assert "optimal-f.f" in parents[0].data.metrics and "optimal-f.improvement_pct.f" in parents[0].data.metrics
    children = client.search_runs([experiment.experiment_id], f"tags.mlflow.parentRunId = '{ids[0]}'")
    roles = {c.info.run_name: c.data.tags.get("doeflow.role") for c in children}
    assert roles["base"] == "design" and roles["optimal-f"] == "optimum" and roles["direct-f"] == "direct"
    assert {r for n, r in roles.items() if n.startswith("α=")} == {"sweep"}
    inputs = {d.dataset.name: d for d in client.get_run(ids[0]).inputs.dataset_inputs}
    assert set(inputs) == {"doe", "holdout"}
    contexts = {n: {t.key: t.value for t in d.tags}["mlflow.data.context"] for n, d in inputs.items()}
    assert contexts == {"doe": "training", "holdout": "evaluation"}
    schema = json.loads(inputs["doe"].dataset.schema)
    assert {"x", "y", "f", "g"} <= {c["name"] for c in schema["mlflow_colspec"]}
