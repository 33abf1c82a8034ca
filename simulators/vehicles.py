"""The linear vehicle models' shared machinery and the quarter-car, with any passive strut network.

Every model assembles its mass, damping and stiffness matrices from the strut network
through one realisation, then shares the batched kernel for time metrics and H2 indices.
The half-car roll model is in :mod:`doeflow.simulators.half_car`.

Quarter-car (docs/models.md): ``ms zs'' = F_strut,  mu zu'' = -F_strut + kt (zr - zu)``.
"""

from __future__ import annotations

import math
from functools import cached_property
from typing import Any, ClassVar, Mapping, Sequence

import numpy as np
import pandas as pd

from doeflow.errors import ConfigError
from doeflow.validation import as_float, join_path
from doeflow.simulators.base import ParameterSpec, Pole, SimResult, doeflow_version, pole_notes, validate_parameter_table
from doeflow.simulators.kernel import TimeGrid, frequency_response, h2_norms, poles, simulate_batch
from doeflow.simulators.mechanics import MechanicalModel, ModelBuilder, OutputTerm, Term, difference, reduce_to_state_space
from doeflow.simulators.networks import (Network, layout_name, require_static_path, require_static_stiffness,
                                         resolve_layout)
from doeflow.simulators.roads import HalfSine, Iso8608, Road, make_road, refuse_level
from doeflow.simulators.weighting import WEIGHTINGS, metrics_on_request, weighted_metrics, weighted_series

__all__ = ["LinearVehicle", "QuarterCar", "DEFAULT_KAPPA", "DEFAULT_SPEED"]


def output_unit(output: str) -> str:
    """SI unit of a vehicle output by its name (``zs_acc`` m/s^2, ``roll`` rad, ``tire_load`` N, ...)."""
    for weighting in WEIGHTINGS:  # a weighted signal (zs_acc_wk) keeps its signal's unit
        output = output.removesuffix(f"_{weighting}")
    if output.startswith(("roll", "phi")):
        return "rad/s^2" if output.endswith("_acc") else "rad"
    if "force" in output or "load" in output:
        return "N"
    return "m/s^2" if output.endswith("_acc") else "m"

#: Road roughness of ``Phi(n) = kappa |n|^-2`` (m^3/cycle) and speed (m/s) for the H2
#: indices (Smith & Wang), unless the road is an ISO 8608 road, whose class sets them.
DEFAULT_KAPPA = 5e-7
DEFAULT_SPEED = 25.0

_SETTING_NAMES = ("layout", "road", "road_left", "road_right", "t_end", "dt", "h2_kappa", "h2_speed", "rtol",
                  "extra_metrics")

#: Designs simulated per kernel call; bounds memory, not a tuning knob.
_BATCH = 2048

_LEAF_SPECS = {
    "spring": ("N/m", "stiffness"),
    "damper": ("N s/m", "damping"),
    "inerter": ("kg", "inertance"),
}


def _mass(name, default, description):
    return ParameterSpec(name, default, "kg", description, exclusive_minimum=0.0)


def _element(name, default, unit, description):
    return ParameterSpec(name, default, unit, description, minimum=0.0)


#: The struts' elements and the tyre, with the defaults both cars share (per corner).
STRUT_AND_TYRE = (
    _element("k", 24000.0, "N/m", "suspension stiffness"),
    _element("c", 1200.0, "N s/m", "suspension damping"),
    _element("b", 20.0, "kg", "inertance"),
    ParameterSpec("kt", 70000.0, "N/m", "tyre stiffness", exclusive_minimum=0.0),
    _element("k1", 48000.0, "N/m", "series-layout stiffness beside the damper"),
    _element("k2", 48000.0, "N/m", "series-layout stiffness beside the inerter"),
)


class LinearVehicle:
    """Shared machinery of the LTI vehicle models.

    Parameters
    ----------
    layout : str or Network
        ``base``, ``parallel``, ``series`` or a network expression.
    road, road_left, road_right : mapping or Road, optional
        Road settings (``{"kind": "half-sine", "height": 0.05, ...}``).  The half-car
        takes either ``road`` (with ``side = left | right | both``) or the two sides.
    t_end, dt : float
        Simulated window ``[0, t_end]`` sampled every ``dt`` (``t_end`` a multiple of ``dt``).
    h2_kappa, h2_speed : float, optional
        Random-road roughness and speed for the H2 indices.
    extra_metrics : sequence of str, optional
        Metrics computed only on request (:attr:`weighted_metrics`, the ISO 2631-1 weighted
        accelerations): each adds the weighting filter's eight states to the model.
    names : mapping, optional
        How to name each setting in error messages: ``{"layout": "--layout"}`` on the CLI,
        ``{"layout": "simulator.layout"}`` for a study file.  Keys: ``layout``, ``road``,
        ``road_left``, ``road_right``, ``t_end``, ``dt``, ``h2_kappa``, ``h2_speed``, ``extra_metrics``.
    """

    model: ClassVar[str] = ""
    base_parameters: ClassVar[tuple[ParameterSpec, ...]] = ()
    default_layout: ClassVar[str] = "parallel"
    rms_metrics: ClassVar[dict[str, str]] = {}
    peak_metrics: ClassVar[dict[str, str]] = {}
    h2_metrics: ClassVar[dict[str, str]] = {}
    #: On request only: metric -> (``rms``, ``vdv`` or ``h2``, output, weighting) (doeflow.simulators.weighting).
    weighted_metrics: ClassVar[dict[str, tuple[str, str, str]]] = {}

    def __init__(
        self,
        layout: str | Network | None = None,
        road: Mapping[str, Any] | Road | None = None,
        road_left: Mapping[str, Any] | Road | None = None,
        road_right: Mapping[str, Any] | Road | None = None,
        t_end: float = 5.0,
        dt: float = 0.001,
        h2_kappa: float | None = None,
        h2_speed: float | None = None,
        names: Mapping[str, str] | None = None,
        rtol: float | None = None,
        extra_metrics: Sequence[str] | None = None,
    ) -> None:
        self.names = {key: key for key in _SETTING_NAMES} | dict(names or {})
        name = self.names
        if rtol is not None:  # the linear models are solved exactly
            raise ConfigError(f"{name['rtol']}: applies to quarter-car-mechanism only")
        self.network = resolve_layout(layout if layout is not None else self.default_layout, name["layout"])
        self.t_end = as_float(t_end, name["t_end"], exclusive_minimum=0.0)
        self.dt = as_float(dt, name["dt"], exclusive_minimum=0.0)
        ratio = self.t_end / self.dt
        if abs(ratio - round(ratio)) > 1e-6 * max(1.0, ratio):
            raise ConfigError(
                f"{name['t_end']}: must be a whole number of dt steps (t_end = {self.t_end:g}, dt = {self.dt:g})"
            )
        if ratio > 2e7:
            raise ConfigError(f"{name['dt']}: {round(ratio)} steps is too many (at most 2e7)")
        self.grid = TimeGrid(self.t_end, self.dt)
        self.roads = self._resolve_roads(road, road_left, road_right)
        sides = ("road_left", "road_right") if road_left is not None or road_right is not None else ("road", "road")
        for j, given in enumerate(self.roads):
            if given is None or isinstance(given, Iso8608):  # a random road is never level (and costly to sample)
                continue
            plus, minus = given.sample(self.grid.times)
            if not (np.any(plus) or np.any(minus)):
                refuse_level(given, self.t_end, name[sides[j]], name["t_end"])
        self.h2_kappa = None if h2_kappa is None else as_float(h2_kappa, name["h2_kappa"], exclusive_minimum=0.0)
        self.h2_speed = None if h2_speed is None else as_float(h2_speed, name["h2_speed"], exclusive_minimum=0.0)
        self._parameters = self._parameter_specs()
        require_static_path(self.network, name["layout"])
        self.mechanical_model = self._build(self.network)
        extra = [] if extra_metrics is None else extra_metrics
        if isinstance(extra, str) or not all(m in self.weighted_metrics for m in extra):
            bad = extra if isinstance(extra, str) else next(m for m in extra if m not in self.weighted_metrics)
            raise ConfigError(f"{name['extra_metrics']}: {bad!r} is not a metric computed on request; "
                              f"valid: {', '.join(self.weighted_metrics)} (a list)")
        self.extra_metrics = tuple(m for m in self.weighted_metrics if m in extra)

    # ------------------------------------------------------------------ description

    @property
    def layout(self) -> str:
        return layout_name(self.network)

    @property
    def parameters(self) -> dict[str, ParameterSpec]:
        return dict(self._parameters)

    def defaults(self) -> dict[str, float]:
        return {n: s.default for n, s in self._parameters.items() if s.default is not None}

    @property
    def used_parameters(self) -> tuple[str, ...]:
        """The parameters the layout's model reads (the others are ignored: ``base`` has no ``b``)."""
        return tuple(filter(self.mechanical_model.parameter_names().__contains__, self._parameters))  # read once

    @property
    def metric_names(self) -> tuple[str, ...]:
        return tuple(self.rms_metrics) + tuple(self.peak_metrics) + tuple(self.h2_metrics) + self.extra_metrics

    @property
    def _known_metrics(self) -> tuple[str, ...]:
        """Every metric :meth:`simulate_many` computes when asked, requested or not."""
        return self.metric_names + tuple(m for m in self.weighted_metrics if m not in self.extra_metrics)

    @property
    def output_names(self) -> tuple[str, ...]:
        return self.mechanical_model.output_names + tuple(self._weighted_outputs)

    @property
    def _weighted_outputs(self) -> dict[str, tuple[str, str]]:
        """The weighted signals the requested time metrics rate (``zs_acc_wk``: ``zs_acc``, ``wk``)."""
        return {f"{output}_{w}": (output, w) for m, (kind, output, w) in self.weighted_metrics.items()
                if m in self.extra_metrics and kind in ("rms", "vdv")}

    @property
    def metric_units(self) -> dict[str, str]:
        """The unit of every metric (``rms_``, ``peak_`` and ``h2_`` carry their output's)."""
        weighted = {m: "m/s^1.75" if kind == "vdv" else output_unit(output)  # a dose: (m/s^2)^4 s, to the 1/4
                    for m, (kind, output, _) in self.weighted_metrics.items()}
        return {m: weighted.get(m) or output_unit(m.split("_", 1)[1]) for m in self.metric_names}

    def _parameter_specs(self) -> dict[str, ParameterSpec]:
        specs = {p.name: p for p in self.base_parameters}
        # Leaves of a user network join the parameter names; those without a default
        # must then be given.
        for leaf in self.network.leaves():
            if isinstance(leaf.value, str) and leaf.value not in specs:
                unit, what = _LEAF_SPECS[leaf.kind]
                specs[leaf.value] = _element(leaf.value, None, unit, f"{what} of the layout")
        return specs

    def settings(self) -> dict[str, Any]:
        data: dict[str, Any] = {"model": self.model, "layout": self.layout, "doeflow": doeflow_version()}
        data.update(self._road_settings())
        data.update(t_end=self.t_end, dt=self.dt, h2_kappa=self.kappa, h2_speed=self.speed)
        if self.extra_metrics:  # only then, so that the models of earlier studies keep their digests
            data["extra_metrics"] = list(self.extra_metrics)
        files = [road.file_sha256 for road in self.roads if road is not None and road.file_sha256]
        return {**data, "road_sha256": ",".join(files)} if files else data

    @property
    def kappa(self) -> float:
        if self.h2_kappa is not None:
            return self.h2_kappa
        iso = next((r for r in self.roads if isinstance(r, Iso8608)), None)
        return iso.kappa if iso is not None else DEFAULT_KAPPA

    @property
    def speed(self) -> float:
        if self.h2_speed is not None:
            return self.h2_speed
        iso = next((r for r in self.roads if isinstance(r, Iso8608)), None)
        return iso.speed if iso is not None else DEFAULT_SPEED

    # ------------------------------------------------------------------ to implement

    def _build(self, network: Network) -> MechanicalModel:
        raise NotImplementedError

    def _resolve_roads(self, road, road_left, road_right) -> tuple[Road | None, ...]:
        raise NotImplementedError

    def _road_settings(self) -> dict[str, Any]:
        raise NotImplementedError

    # ------------------------------------------------------------------ evaluation

    @cached_property
    def _road_samples(self) -> tuple[np.ndarray, np.ndarray]:
        t = self.grid.times
        plus = np.zeros((t.size, len(self.roads)))
        minus = np.zeros_like(plus)
        for j, road in enumerate(self.roads):
            if road is not None:
                plus[:, j], minus[:, j] = road.sample(t)
        return plus, minus

    def road_profile(self) -> dict[str, np.ndarray]:
        """The road height under each tyre on the simulation grid."""
        plus, _ = self._road_samples
        return {name: plus[:, j] for j, name in enumerate(self.mechanical_model.inputs)}

    def validate_params(self, params: Mapping[str, Any], path: str = "params") -> dict[str, np.ndarray]:
        """Every parameter completed and checked; a strut that carries no steady load is refused."""
        full = validate_parameter_table(params, self._parameters, path)
        require_static_stiffness(self.network, full, path)
        return full

    def _metrics_for_group(self, ss, return_series=False, wanted=None) -> tuple[dict[str, np.ndarray], Any]:
        wanted = set(self.metric_names if wanted is None else wanted)
        rms_metrics = {m: c for m, c in self.rms_metrics.items() if m in wanted}
        peak_metrics = {m: c for m, c in self.peak_metrics.items() if m in wanted}
        h2_metrics = {m: c for m, c in self.h2_metrics.items() if m in wanted}
        metrics: dict[str, np.ndarray] = {}
        response, channels = None, []
        if rms_metrics or peak_metrics or return_series:
            if return_series:
                channels = list(ss.output_names)
            else:
                channels = list(dict.fromkeys(list(rms_metrics.values()) + list(peak_metrics.values())))
            C, D = ss.select(channels)
            plus, minus = self._road_samples
            peak_mask = np.array([c in peak_metrics.values() for c in channels])
            response = simulate_batch(ss.A, ss.B, C, D, plus, minus, self.dt, peak_mask, return_series)
            rms = response.rms
            for metric, channel in rms_metrics.items():
                metrics[metric] = rms[:, channels.index(channel)]
            for metric, channel in peak_metrics.items():
                metrics[metric] = response.peaks[:, channels.index(channel)]
        scale = 2 * math.pi * math.sqrt(self.kappa * self.speed)
        if h2_metrics:
            Ch, Dh = ss.select(list(h2_metrics.values()))
            norms = h2_norms(ss.A, ss.B, Ch, Dh) * scale
            for i, metric in enumerate(h2_metrics):
                metrics[metric] = norms[:, i]
        weighted = {m: spec for m, spec in self.weighted_metrics.items() if m in wanted}
        if weighted:
            metrics.update(weighted_metrics(ss, weighted, *self._road_samples, self.dt, scale))
        return {m: metrics[m] for m in self._known_metrics if m in metrics}, (response, channels)

    def _state_space_groups(self, params: dict[str, np.ndarray]):
        n = len(next(iter(params.values())))
        return reduce_to_state_space(self.mechanical_model, params, n)

    def simulate_many(
        self,
        table: pd.DataFrame | Mapping[str, Any],
        path: str = "params",
        metrics: list[str] | tuple[str, ...] | None = None,
    ) -> pd.DataFrame:
        """Metrics of every design (row) of ``table``; missing parameters take defaults.

        Parameters
        ----------
        table : DataFrame or mapping of columns
            One row per design, columns named after parameters.
        path : str
            Names the source of the values in error messages.
        metrics : sequence of str, optional
            Compute only these (e.g. only the H2 indices, which need no time simulation).
        """
        frame = table if isinstance(table, pd.DataFrame) else pd.DataFrame(table)
        wanted = list(self.metric_names if metrics is None else metrics)
        for name in wanted:
            if name not in self._known_metrics:
                raise ConfigError(f"metrics: unknown metric {name!r}; valid: {', '.join(self._known_metrics)}")
        n = len(frame)
        out = {m: np.empty(n) for m in self._known_metrics if m in wanted}
        for lo in range(0, n, _BATCH):
            part = frame.iloc[lo:lo + _BATCH]
            columns = {c: part[c].to_numpy(dtype=float) for c in part.columns}
            params = self.validate_params(columns, path)
            params = {k: np.broadcast_to(v, (len(part),)) for k, v in params.items()}
            for idx, ss in self._state_space_groups(params):
                values, _ = self._metrics_for_group(ss, wanted=wanted)
                for name, column in values.items():
                    out[name][lo + idx] = column
        return pd.DataFrame(out, index=frame.index)

    def simulate(self, params: Mapping[str, float] | None = None, path: str = "params") -> SimResult:
        """One design, with every output as a time series, its poles and notes."""
        full = self.validate_params(dict(params or {}), path)
        ((_, ss),) = self._state_space_groups(full)
        metrics, (response, channels) = self._metrics_for_group(ss, return_series=True)
        outputs = {name: response.series[0, :, i] for i, name in enumerate(channels)}
        for name, (output, weighting) in self._weighted_outputs.items():
            outputs[name] = weighted_series(ss, [output], WEIGHTINGS[weighting], *self._road_samples, self.dt)[0, :, 0]
        pole_values = poles(ss.A)[0]
        pole_list = tuple(Pole(float(p.real), float(p.imag)) for p in pole_values)
        return SimResult(
            params={k: float(v[0]) for k, v in full.items()},
            metrics={k: float(v[0]) for k, v in metrics.items()},
            time=self.grid.times,
            outputs=outputs,
            poles=pole_list,
            notes=tuple(pole_notes(pole_list)),
        )

    def state_space(self, params: Mapping[str, float] | None = None):
        """``(A, B, C, D, output_names)`` of one design (road displacement inputs)."""
        full = self.validate_params(dict(params or {}))
        ((_, ss),) = self._state_space_groups(full)
        return ss.A[0], ss.B[0], ss.C[0], ss.D[0], ss.output_names

    def frequency_response(
        self, params: Mapping[str, float] | None, frequencies_hz: np.ndarray, outputs: list[str] | None = None
    ) -> dict[str, np.ndarray]:
        """Complex response from each road input to the outputs: ``{output: (F, m)}``."""
        full = self.validate_params(dict(params or {}))
        ((_, ss),) = self._state_space_groups(full)
        names = outputs or list(self.output_names)
        weighted = self._weighted_outputs
        signals = list(dict.fromkeys(weighted[n][0] if n in weighted else n for n in names))
        C, D = ss.select(signals)
        H = frequency_response(ss.A, ss.B, C, D, frequencies_hz)[0]
        out = {}
        for name in names:
            signal, weighting = weighted.get(name, (name, None))
            gain = 1.0 if weighting is None else WEIGHTINGS[weighting].response(frequencies_hz)[:, None]
            out[name] = H[:, signals.index(signal), :] * gain
        return out


class QuarterCar(LinearVehicle):
    """Quarter-car with a strut network between sprung and unsprung mass."""

    model = "quarter-car"
    base_parameters = (_mass("ms", 63.0, "sprung mass"), _mass("mu", 12.0, "unsprung mass")) + STRUT_AND_TYRE
    rms_metrics = {
        "rms_zs": "zs",
        "rms_zs_acc": "zs_acc",
        "rms_tire_deflection": "tire_deflection",
        "rms_suspension_deflection": "suspension_deflection",
        "rms_inerter_force": "inerter_force",
    }
    peak_metrics = {"peak_zs": "zs", "peak_suspension_deflection": "suspension_deflection"}
    h2_metrics = {
        "h2_zs_acc": "zs_acc",
        "h2_tire_load": "tire_load",
        "h2_suspension_deflection": "suspension_deflection",
    }
    weighted_metrics = metrics_on_request("zs_acc")

    def _build(self, network):
        b = ModelBuilder()
        zs = b.add_coordinate("zs", "ms")
        zu = b.add_coordinate("zu", "mu")
        forces = network.realise(b, zs, zu)
        road = b.add_input("road")
        b.add_tyre(zu, "kt", road)
        b.add_output("zs", OutputTerm("x", zs), unit="m")
        b.add_output("zs_acc", OutputTerm("a", zs), unit="m/s^2")
        b.add_output("zu", OutputTerm("x", zu), unit="m")
        b.add_output("tire_deflection", OutputTerm("x", zu), OutputTerm("u", input=road, scale=-1.0), unit="m")
        b.add_output("suspension_deflection", OutputTerm("x", difference(zs, zu)), unit="m")
        inerters = [i for i, e in enumerate(b.elements) if e.kind == "inerter"]
        for n, i in enumerate(inerters):
            suffix = "" if n == 0 else f"_{n + 1}"
            b.add_output(f"inerter_force{suffix}", *b.element_force_terms([i]), unit="N")
        if not inerters:
            b.add_output("inerter_force", unit="N")
        b.add_output("strut_force", *b.element_force_terms(forces), unit="N")
        b.add_output(
            "tire_load",
            OutputTerm("u", input=road, param="kt"),
            OutputTerm("x", zu, scale=-1.0, param="kt"),
            unit="N",
        )
        return b.build()

    def _resolve_roads(self, road, road_left, road_right):
        name = self.names
        if road_left is not None or road_right is not None:
            key = "road_left" if road_left is not None else "road_right"
            raise ConfigError(f"{name[key]}: the quarter-car has one road; use {name['road']}")
        if isinstance(road, Mapping) and "side" in road:
            raise ConfigError(f"{join_path(name['road'], 'side')}: applies to the half-car only")
        return (make_road(road, name["road"], HalfSine()),)

    def _road_settings(self):
        return {"road": self.roads[0].settings()}
