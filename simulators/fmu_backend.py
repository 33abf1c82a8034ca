"""Models exported from other tools: ``model = "fmu:path/to/model.fmu"`` through FMPy.

FMI 2.0 and 3.0, co-simulation (preferred when the FMU offers it) or model exchange (FMPy's
own solver).  Study parameter names map to the FMU's parameters by name (a dotted name
``spring.c`` as ``spring_c``) or through an explicit map
(``[simulator.fmu] parameters = { k = "spring.c" }``).  Every output variable ``v`` gives
three metrics on the sampled window: ``rms_v``, ``peak_v`` (largest absolute value) and
``final_v``, dots in names becoming underscores.  The window is ``[start_time, t_end]``
sampled every ``dt`` (``[simulator]`` or ``--t-end``/``--dt``; default the FMU's default
experiment).  An FMU is expensive: the pipeline sends one point per task.
"""

from __future__ import annotations

import hashlib
import math
import re
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import pandas as pd

from doeflow.errors import ConfigError, SimulationError
from doeflow.simulators.base import ParameterSpec, SimResult, doeflow_version, validate_parameter_table

__all__ = ["FmuSimulator", "metric_base"]


def metric_base(variable: str) -> str:
    """The metric stem of an FMU variable, an identifier: ``body.r[1]`` -> ``body_r_1``,
    ``der(body.v)`` -> ``der_body_v``; any other character becomes an underscore too."""
    stem = variable.replace("]", "").replace(")", "")
    return re.sub(r"\W", "_", stem)


def _fmpy():
    try:
        import fmpy
    except ImportError:  # an optional dependency
        raise ConfigError("simulator.model: fmu: models need FMPy; install doeflow[fmu] (pip install fmpy)") from None
    return fmpy


class FmuSimulator:
    """An FMU as a :class:`~doeflow.simulators.base.Simulator`.

    Parameters
    ----------
    path : str
        The ``.fmu`` file (relative paths from the current folder).
    t_end, dt, start_time : float, optional
        The window and the output step [s] (default: the FMU's default experiment).
    fmu : mapping, optional
        ``{"parameters": {study name: FMU variable}, "outputs": [FMU variables]}``.
    names : mapping, optional
        How to name settings in messages.
    """

    #: What follows ``fmu:`` in a model's name (error messages list it).
    ADDRESS = "FILE.fmu"

    @classmethod
    def from_address(cls, address: str, names: Mapping[str, str] | None = None, **settings: Any) -> FmuSimulator:
        names = dict(names or {})
        for key in settings:
            if key not in ("t_end", "dt", "fmu", "start_time"):
                raise ConfigError(f"{names.get(key, f'simulator.{key}')}: does not apply to an fmu: model")
        return cls(address, names=names, **settings)

    def __init__(self, path: str, t_end: float | None = None, dt: float | None = None, start_time: float | None = None,
                 fmu: Mapping[str, Any] | None = None, names: Mapping[str, str] | None = None) -> None:
        fmpy = _fmpy()
        from fmpy.model_description import read_model_description

        self.names = {"model": "simulator.model", "fmu": "simulator.fmu", "t_end": "simulator.t_end",
                      "dt": "simulator.dt"} | dict(names or {})
        self.path = str(path)
        self.model = f"fmu:{self.path}"
        file = Path(self.path)
        if not file.is_file():
            raise ConfigError(f"{self.names['model']}: no such FMU file {self.path!r}")
        try:
            self.description = read_model_description(str(file), validate=False)
        except Exception as exc:  # noqa: BLE001 - a zip without a model description, a broken XML, ...
            raise ConfigError(f"{self.names['model']}: {self.path!r} is not an FMU ({type(exc).__name__}: {exc})") from None
        md = self.description
        if md.fmiVersion not in ("2.0", "3.0"):
            raise ConfigError(f"{self.names['model']}: FMI {md.fmiVersion} is not supported (2.0 and 3.0 are)")
        self.fmi_type = "CoSimulation" if md.coSimulation is not None else "ModelExchange"
        self.sha256 = hashlib.sha256(file.read_bytes()).hexdigest()[:16]
        experiment = md.defaultExperiment
        self.start_time = float(start_time if start_time is not None else
                                (experiment.startTime if experiment and experiment.startTime else 0.0) or 0.0)
        default_stop = float(experiment.stopTime) if experiment and experiment.stopTime else 1.0
        self.t_end = float(t_end) if t_end is not None else default_stop
        default_step = float(experiment.stepSize) if experiment and experiment.stepSize else (self.t_end - self.start_time) / 500
        self.dt = float(dt) if dt is not None else default_step
        if not self.t_end > self.start_time:
            raise ConfigError(f"{self.names['t_end']}: must exceed the start time {self.start_time:g}, got {self.t_end:g}")
        if not 0 < self.dt <= self.t_end - self.start_time:
            raise ConfigError(f"{self.names['dt']}: must lie in (0, {self.t_end - self.start_time:g}], got {self.dt:g}")
        variables = {v.name: v for v in md.modelVariables}
        self._variables = variables
        settings = dict(fmu or {})
        unknown = set(settings) - {"parameters", "outputs"}
        if unknown:
            raise ConfigError(f"{self.names['fmu']}.{sorted(unknown)[0]}: unknown key; valid: parameters, outputs")
        tunable = {v.name: v for v in md.modelVariables
                   if v.causality in ("parameter", "input") and v.type in ("Real", "Float64", "Float32", "Integer")}
        mapping: dict[str, str] = {}
        for study_name, variable in dict(settings.get("parameters") or {}).items():
            if variable not in tunable:
                raise ConfigError(f"{self.names['fmu']}.parameters.{study_name}: {variable!r} is not a parameter or "
                                  f"input of the FMU; valid: {', '.join(sorted(tunable)) or 'none'}")
            mapping[study_name] = variable
        mapped = set(mapping.values())
        for variable in tunable:
            if variable not in mapped:  # by name; a dotted name as its underscore form
                mapping.setdefault(metric_base(variable), variable)
        self.mapping = mapping
        outputs = list(settings.get("outputs") or [v.name for v in md.modelVariables if v.causality == "output"])
        for variable in outputs:
            if variable not in variables:
                raise ConfigError(f"{self.names['fmu']}.outputs: {variable!r} is not a variable of the FMU; valid: "
                                  f"{', '.join(sorted(variables))}")
        if not outputs:
            raise ConfigError(f"{self.names['model']}: the FMU has no output variables; name some in "
                              f"{self.names['fmu']}.outputs")
        stems: dict[str, str] = {}
        for variable in outputs:
            other = stems.setdefault(metric_base(variable), variable)
            if other != variable or outputs.count(variable) > 1:
                what = (f"{variable!r} is listed twice" if other == variable
                        else f"{other!r} and {variable!r} would both give")
                raise ConfigError(f"{self.names['fmu']}.outputs: {what} the metrics *_{metric_base(variable)}; "
                                  "list each once")
        self.outputs = tuple(outputs)
        self._parameters = {}
        for study_name, variable in mapping.items():
            v = tunable[variable]
            start = float(v.start) if v.start not in (None, "") else 0.0
            self._parameters[study_name] = ParameterSpec(study_name, start, getattr(v, "unit", None) or "",
                                                         v.description or f"FMU variable {variable}")
        self._unzipped: str | None = None
        self._fmpy = fmpy

    # ------------------------------------------------------------------ description

    layout = None

    @property
    def parameters(self) -> dict[str, ParameterSpec]:
        return dict(self._parameters)

    @property
    def metric_names(self) -> tuple[str, ...]:
        return tuple(f"{kind}_{metric_base(v)}" for v in self.outputs for kind in ("rms", "peak", "final"))

    @property
    def metric_units(self) -> dict[str, str]:
        units = {}
        for v in self.outputs:
            unit = getattr(self._variables[v], "unit", None) or ""
            for kind in ("rms", "peak", "final"):
                units[f"{kind}_{metric_base(v)}"] = unit
        return units

    @property
    def output_names(self) -> tuple[str, ...]:
        return self.outputs

    def defaults(self) -> dict[str, float]:
        return {n: s.default for n, s in self._parameters.items()}

    def settings(self) -> dict[str, Any]:
        # The FMU's hash is in every point's key: a re-exported model is simulated again; so is
        # doeflow's version, whose code turns the FMU's outputs into metrics.
        return {"model": self.model, "doeflow": doeflow_version(), "fmu_sha256": self.sha256,
                "fmi_type": self.fmi_type, "start_time": self.start_time, "t_end": self.t_end, "dt": self.dt,
                "fmu": {"parameters": dict(self.mapping), "outputs": list(self.outputs)}}

    def validate_params(self, params: Mapping[str, Any], path: str = "params") -> dict[str, np.ndarray]:
        return validate_parameter_table(params, self._parameters, path)

    # ------------------------------------------------------------------ evaluation

    def _run(self, params: Mapping[str, float]) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        if self._unzipped is None:
            self._unzipped = self._fmpy.extract(self.path)  # once per process, not once per point
        start_values = {self.mapping[name]: float(value) for name, value in params.items()
                        if name in self.mapping}
        try:
            result = self._fmpy.simulate_fmu(
                self._unzipped, model_description=self.description, fmi_type=self.fmi_type,
                start_time=self.start_time, stop_time=self.t_end, output_interval=self.dt,
                step_size=self.dt if self.fmi_type == "CoSimulation" else None,
                start_values=start_values, output=list(self.outputs))
        except Exception as exc:  # noqa: BLE001 - the exported model's own failure
            raise SimulationError(f"{self.model} failed at {dict(params)}: {type(exc).__name__}: {exc}") from exc
        return np.asarray(result["time"], dtype=float), {v: np.asarray(result[v], dtype=float) for v in self.outputs}

    def _metrics(self, series: Mapping[str, np.ndarray]) -> dict[str, float]:
        metrics = {}
        for v, x in series.items():
            stem = metric_base(v)
            metrics[f"rms_{stem}"] = float(np.sqrt(np.mean(x * x)))
            metrics[f"peak_{stem}"] = float(np.max(np.abs(x)))
            metrics[f"final_{stem}"] = float(x[-1])
        bad = [k for k, value in metrics.items() if not math.isfinite(value)]
        if bad:
            raise SimulationError(f"{self.model}: metric {bad[0]} is not finite")
        return metrics

    def simulate(self, params: Mapping[str, float] | None = None, path: str = "params") -> SimResult:
        full = {k: float(v[0]) for k, v in self.validate_params(dict(params or {}), path).items()}
        time, series = self._run(full)
        return SimResult(params=full, metrics=self._metrics(series), time=time, outputs=series,
                         notes=(f"FMI {self.description.fmiVersion} {self.fmi_type} through FMPy",))

    def simulate_many(self, table: pd.DataFrame, path: str = "params") -> pd.DataFrame:
        frame = table if isinstance(table, pd.DataFrame) else pd.DataFrame(table)
        rows = []
        for _, row in frame.iterrows():
            full = {k: float(v[0]) for k, v in self.validate_params(row.to_dict(), path).items()}
            rows.append(self._metrics(self._run(full)[1]))
        return pd.DataFrame(rows, index=frame.index)
