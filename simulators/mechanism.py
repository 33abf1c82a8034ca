"""The inerter as a mechanism: a quarter car whose inerter is a rack, a pinion, a gear train
and a flywheel (``model = "quarter-car-mechanism"``).

The ideal inerter's force is ``b (zu'' - zs'')``.  Here the same strut position holds:

* a **rack** fixed to the unsprung mass (``m_rack`` moves with it), sliding in a housing on
  the sprung mass;
* a **pinion** (radius ``r1``) on a shaft with a **gear wheel** (``r2``) driving the
  **flywheel** pinion (``r3``) and the flywheel (inertia ``J``).  The rotating train, seen
  at the rack, is the mass ``m_train = (J_pinion + J_gear + J (r2 / r3)^2) / r1^2``; with
  ``J_pinion = J_gear = 0`` that is the gear-train inertance ``J (r2 / (r1 r3))^2`` of
  :func:`~doeflow.simulators.inertance.gear_inertance`;
* the **rack-pinion mesh** as a stiff spring-damper (``k_mesh``, ``c_mesh``) on the mesh
  deflection ``delta = (zu - zs) - r1 theta``, with a **backlash** dead zone of total width
  ``backlash`` (smoothed over 0.1 % of it) in which no force is transmitted;
* **friction** in the rack-pinion contact, proportional to the mesh load: Coulomb with a
  Stribeck peak, ``mu(v) = mu_sliding + (mu_static - mu_sliding) exp(-(v / v_stribeck)^2)``,
  times ``tanh(v / (0.1 v_stribeck))`` (the regularisation that keeps an implicit solver
  accurate), plus ``c_viscous v``, where ``v = zu' - zs'``;
* an **efficiency** ``eta`` of the mesh: the train receives ``eta`` of the power flowing into
  it and gives back ``eta`` of what it returns (the torque factor ``eta^tanh(P / 1 mW)``), so
  the mechanism stays passive.

The force between the terminals is ``mesh force + friction force`` (``inerter_force``).
The model is nonlinear and stiff (the mesh's time constants are ~1e-5 s against the car's
~0.1 s): it is integrated with SciPy's Radau IIA (order 5, implicit, L-stable) at ``rtol``
(default 1e-6) with absolute tolerances scaled to each state, and sampled on the study's
time grid.  The H2 (random-road) indices are those of its linear part (the train as an ideal
inertance ``m_train``, the rack with the unsprung mass, no friction, backlash or mesh
compliance); say so wherever they are used.
"""

from __future__ import annotations

import math
from typing import Any, Callable, Mapping

import numpy as np
import pandas as pd

from doeflow.errors import ConfigError, SimulationError
from doeflow.simulators.base import ParameterSpec, SimResult, validate_parameter_table
from doeflow.validation import as_float, join_path

__all__ = ["QuarterCarMechanism", "train_inertance", "MECHANISM_DEFAULTS"]

_STEEL = 7850.0  # kg/m^3
_FACE = 0.015  # m, the source's tooth face width

#: Defaults: the source's rack, gear and flywheel values; the gear wheel's, pinion's and
#: rack's own inertia (not listed in the source) from solid steel parts of the stated sizes.
MECHANISM_DEFAULTS: dict[str, float] = {
    "J": 4e-5,  # kg m^2, the flywheel (0.04 g m^2)
    "r1": 0.010,
    "r2": 0.050,
    "r3": 0.010,
    "m_rack": _STEEL * _FACE * _FACE * 0.15,  # a 15 x 15 x 150 mm rack: 0.265 kg
    "J_pinion": 0.5 * _STEEL * math.pi * 0.010**4 * _FACE,  # 1.85e-6 kg m^2
    "J_gear": 0.5 * _STEEL * math.pi * 0.050**4 * _FACE,  # 1.16e-3 kg m^2
    "k_mesh": 1e9,
    "c_mesh": 1e6,
    "mu_static": 0.12,
    "mu_sliding": 0.10,
    "v_stribeck": 0.001,
    "c_viscous": 0.0,
    "backlash": 5e-5,  # m (0.05 mm), a typical rack-pinion backlash; not given by the source
    "efficiency": 1.0,  # the friction model carries the losses; below 1 adds a mesh loss
}

_SPECS = (
    ParameterSpec("ms", 63.0, "kg", "sprung mass", exclusive_minimum=0.0),
    ParameterSpec("mu", 12.0, "kg", "unsprung mass", exclusive_minimum=0.0),
    ParameterSpec("k", 24000.0, "N/m", "suspension stiffness", minimum=0.0),
    ParameterSpec("c", 1200.0, "N s/m", "suspension damping", minimum=0.0),
    ParameterSpec("kt", 70000.0, "N/m", "tyre stiffness", exclusive_minimum=0.0),
    ParameterSpec("J", MECHANISM_DEFAULTS["J"], "kg m^2", "flywheel inertia", minimum=0.0),
    ParameterSpec("r1", MECHANISM_DEFAULTS["r1"], "m", "rack pinion radius", exclusive_minimum=0.0),
    ParameterSpec("r2", MECHANISM_DEFAULTS["r2"], "m", "gear wheel radius", exclusive_minimum=0.0),
    ParameterSpec("r3", MECHANISM_DEFAULTS["r3"], "m", "flywheel pinion radius", exclusive_minimum=0.0),
    ParameterSpec("m_rack", MECHANISM_DEFAULTS["m_rack"], "kg", "rack mass", minimum=0.0),
    ParameterSpec("J_pinion", MECHANISM_DEFAULTS["J_pinion"], "kg m^2", "rack pinion inertia", minimum=0.0),
    ParameterSpec("J_gear", MECHANISM_DEFAULTS["J_gear"], "kg m^2", "gear wheel inertia", minimum=0.0),
    ParameterSpec("k_mesh", 1e9, "N/m", "rack-pinion mesh stiffness", exclusive_minimum=0.0),
    ParameterSpec("c_mesh", 1e6, "N s/m", "rack-pinion mesh damping", minimum=0.0),
    ParameterSpec("mu_static", 0.12, "", "static friction coefficient", minimum=0.0),
    ParameterSpec("mu_sliding", 0.10, "", "sliding friction coefficient", minimum=0.0),
    ParameterSpec("v_stribeck", 0.001, "m/s", "Stribeck velocity", exclusive_minimum=0.0),
    ParameterSpec("c_viscous", 0.0, "N s/m", "viscous friction", minimum=0.0),
    ParameterSpec("backlash", MECHANISM_DEFAULTS["backlash"], "m", "rack-pinion backlash (total)", minimum=0.0),
    ParameterSpec("efficiency", 1.0, "", "mesh efficiency (0, 1]", exclusive_minimum=0.0),
)

_METRIC_UNITS = {
    "rms_zs": "m", "rms_zs_acc": "m/s^2", "rms_tire_deflection": "m", "rms_suspension_deflection": "m",
    "rms_inerter_force": "N", "peak_zs": "m", "peak_suspension_deflection": "m",
    "h2_zs_acc": "m/s^2", "h2_tire_load": "N", "h2_suspension_deflection": "m",
    "rms_mesh_force": "N", "rms_friction_force": "N", "mean_friction_power": "W", "peak_mesh_deflection": "m",
    "effective_inertance": "kg",
}
_OUTPUTS = ("zs", "zs_acc", "zu", "tire_deflection", "suspension_deflection", "inerter_force", "mesh_force",
            "friction_force", "mesh_deflection")


def train_inertance(params: Mapping[str, float]) -> float:
    """The rotating train's inertia seen at the rack [kg]: ``(J_pinion + J_gear + J (r2/r3)^2) / r1^2``."""
    return (params["J_pinion"] + params["J_gear"] + params["J"] * (params["r2"] / params["r3"]) ** 2) / params["r1"] ** 2


def _ramp(x: float, width: float) -> tuple[float, float]:
    """A smooth ``max(x, 0)`` and its slope (exact ``ramp(x) - ramp(-x) = x`` for any width)."""
    root = math.sqrt(x * x + width * width)
    return 0.5 * (x + root), 0.5 * (1.0 + x / root)


class QuarterCarMechanism:
    """Quarter car with a rack-pinion-gear-flywheel inerter beside the spring and damper.

    Parameters
    ----------
    road : mapping or Road, optional
        As for the quarter car (default: the half-sine bump).
    t_end, dt : float
        The window and the output sampling step [s].
    rtol : float
        Relative tolerance of the implicit integrator (default 1e-6).
    h2_kappa, h2_speed : float, optional
        Random road of the H2 indices (of the linear part).
    names : mapping, optional
        How to name settings in messages (``simulator.rtol``).
    """

    model = "quarter-car-mechanism"

    def __init__(self, road=None, t_end: float = 5.0, dt: float = 0.001, rtol: float | None = None,
                 h2_kappa: float | None = None, h2_speed: float | None = None,
                 layout: str | None = None, road_left=None, road_right=None,
                 names: Mapping[str, str] | None = None, extra_metrics=None) -> None:
        from doeflow.simulators.vehicles import QuarterCar

        self.names = {"rtol": "rtol", "layout": "layout"} | dict(names or {})
        if extra_metrics:  # the weighting filters join the linear models' states
            raise ConfigError(f"{self.names.get('extra_metrics', 'extra_metrics')}: applies to quarter-car and "
                              "half-car only (the mechanism model has no metrics on request)")
        if layout not in (None, "parallel"):
            raise ConfigError(f"{self.names['layout']}: the mechanism model has the inerter in parallel with the "
                              f"spring and damper; got {layout!r} (use quarter-car for other layouts)")
        # The linear quarter car gives the time grid, the road and the H2 indices of the linear part.
        self.linear = QuarterCar(layout="parallel", road=road, road_left=road_left, road_right=road_right,
                                 t_end=t_end, dt=dt, h2_kappa=h2_kappa, h2_speed=h2_speed, names=names)
        self.rtol = 1e-6 if rtol is None else as_float(rtol, self.names["rtol"], exclusive_minimum=0.0)
        if not 1e-12 <= self.rtol <= 1e-2:
            raise ConfigError(f"{self.names['rtol']}: must lie in [1e-12, 1e-2], got {self.rtol:g}")
        self._parameters = {s.name: s for s in _SPECS}

    # ------------------------------------------------------------------ description

    layout = "parallel"

    @property
    def grid(self):
        return self.linear.grid

    @property
    def roads(self):
        return self.linear.roads

    @property
    def parameters(self) -> dict[str, ParameterSpec]:
        return dict(self._parameters)

    @property
    def metric_names(self) -> tuple[str, ...]:
        return tuple(_METRIC_UNITS)

    @property
    def metric_units(self) -> dict[str, str]:
        return dict(_METRIC_UNITS)

    @property
    def output_names(self) -> tuple[str, ...]:
        return _OUTPUTS

    def defaults(self) -> dict[str, float]:
        return {n: s.default for n, s in self._parameters.items()}

    def settings(self) -> dict[str, Any]:
        linear = self.linear.settings()
        return {"model": self.model, "layout": "parallel", "doeflow": linear["doeflow"], "road": linear["road"], "t_end": linear["t_end"],
                "dt": linear["dt"], "rtol": self.rtol, "solver": "Radau",
                "h2_kappa": linear["h2_kappa"], "h2_speed": linear["h2_speed"],
                **{k: linear[k] for k in ("road_sha256",) if k in linear}}

    def validate_params(self, params: Mapping[str, Any], path: str = "params") -> dict[str, np.ndarray]:
        full = validate_parameter_table(params, self._parameters, path)
        if np.any(full["efficiency"] > 1.0):
            raise ConfigError(f"{join_path(path, 'efficiency')}: must lie in (0, 1], got {float(np.max(full['efficiency'])):g}")
        # The spring beside the mechanism holds the body up, as in the linear car.
        self.linear.validate_params({n: full[n] for n in self.linear.used_parameters if n in full}, path)
        return full

    # ------------------------------------------------------------------ the model

    def _integrate(self, p: Mapping[str, float], rtol: float | None = None, dense: bool = False):
        from scipy.integrate import solve_ivp

        rtol = self.rtol if rtol is None else rtol
        t = self.grid.times
        road_t, road_z = t, self.linear.road_profile()["road"]
        ms, mu, k, c, kt = p["ms"], p["mu"] + p["m_rack"], p["k"], p["c"], p["kt"]
        m_train = train_inertance(p)
        k_mesh, c_mesh, gap = p["k_mesh"], p["c_mesh"], 0.5 * p["backlash"]
        smooth = max(1e-3 * p["backlash"], 1e-12)
        mu_s, mu_c, v_s, c_v, eta = p["mu_static"], p["mu_sliding"], p["v_stribeck"], p["c_viscous"], p["efficiency"]
        v_reg = 0.1 * v_s
        log_eta = math.log(eta)
        if m_train <= 0:
            raise SimulationError("quarter-car-mechanism: the rotating train has no inertia (J, J_pinion, J_gear all 0)")

        # Plain floats, one instant at a time: the integrator asks for the right-hand side some
        # 20 000 times in a 5 s run, and NumPy's overhead per call on six-element arrays was
        # three quarters of the run's time. exp and tanh stay NumPy's, on floats: math's differ
        # from them by an ulp here and there, which moves the adaptive steps, and the solution
        # by up to the tolerance; with NumPy's it is the one NumPy's array loops give, bit for bit.
        exp, tanh, sqrt = np.exp, np.tanh, math.sqrt

        def forces(zs, vs, zu, vu, q, w, time):
            zr = float(np.interp(time, road_t, road_z))
            delta = (zu - zs) - q
            rate = (vu - vs) - w
            if gap > 0:
                upper, slope_u = _ramp(delta - gap, smooth)
                lower, slope_l = _ramp(-delta - gap, smooth)
                engaged, contact = upper - lower, slope_u + slope_l
            else:
                engaged, contact = delta, 1.0
            mesh = k_mesh * engaged + c_mesh * contact * rate
            v = vu - vs
            ratio = v / v_s
            mu_v = mu_c + (mu_s - mu_c) * float(exp(-(ratio * ratio)))
            friction = mu_v * sqrt(mesh * mesh + 1e-6) * float(tanh(v / v_reg)) + c_v * v
            drive = mesh * float(exp(log_eta * float(tanh(mesh * w / 1e-3)))) if eta < 1.0 else mesh
            strut = k * (zs - zu) + c * (vs - vu)
            return zr, delta, mesh, friction, drive, strut

        def rhs(time, y):
            zs, vs, zu, vu, q, w = y.tolist()
            zr, _, mesh, friction, drive, strut = forces(zs, vs, zu, vu, q, w, time)
            terminal = mesh + friction  # on the sprung mass; its reaction on the unsprung mass
            return [vs, (-strut + terminal) / ms, vu, (strut - terminal - kt * (zu - zr)) / mu, w, drive / m_train]

        scale = 0.05  # m, the bump's order of magnitude: absolute tolerances per state
        atol = rtol * np.array([scale, scale * 10, scale, scale * 10, scale, scale * 10]) * 1e-2
        # One BLAS thread: the 6 x 6 factorisations gain nothing from more, and a thread count
        # that differs between processes (Dask workers run single-threaded) changes the
        # round-off, hence the adaptive steps: results must not depend on where they ran.
        from threadpoolctl import threadpool_limits

        with threadpool_limits(limits=1, user_api="blas"):
            solution = solve_ivp(rhs, (0.0, float(t[-1])), np.zeros(6), method="Radau", t_eval=t, rtol=rtol,
                                 atol=atol, max_step=max(10 * self.grid.dt, 1e-4))
        if not solution.success:
            raise SimulationError(f"quarter-car-mechanism: the integrator failed ({solution.message})")
        zs, vs, zu, vu, _, w = y = solution.y
        zr, delta, mesh, friction, drive, strut = np.array(
            [forces(*state, time) for state, time in zip(y.T.tolist(), t.tolist())]).T
        terminal = mesh + friction
        acc = (-strut + terminal) / ms
        outputs = {"zs": zs, "zs_acc": acc, "zu": zu, "tire_deflection": zu - zr,
                   "suspension_deflection": zs - zu, "inerter_force": terminal, "mesh_force": mesh,
                   "friction_force": friction, "mesh_deflection": delta}
        return outputs, {"n_rhs": int(solution.nfev), "n_jac": int(solution.njev), "n_lu": int(solution.nlu),
                         "friction_power": friction * (vu - vs)}

    def _metrics(self, outputs, extra, p) -> dict[str, float]:
        def rms(x):
            return float(np.sqrt(np.mean(np.square(x))))

        metrics = {
            "rms_zs": rms(outputs["zs"]), "rms_zs_acc": rms(outputs["zs_acc"]),
            "rms_tire_deflection": rms(outputs["tire_deflection"]),
            "rms_suspension_deflection": rms(outputs["suspension_deflection"]),
            "rms_inerter_force": rms(outputs["inerter_force"]),
            "peak_zs": float(np.max(np.abs(outputs["zs"]))),
            "peak_suspension_deflection": float(np.max(np.abs(outputs["suspension_deflection"]))),
            "rms_mesh_force": rms(outputs["mesh_force"]), "rms_friction_force": rms(outputs["friction_force"]),
            "mean_friction_power": float(np.mean(extra["friction_power"])),
            "peak_mesh_deflection": float(np.max(np.abs(outputs["mesh_deflection"]))),
            "effective_inertance": train_inertance(p),
        }
        metrics.update(self._h2(p))
        return metrics

    def _h2(self, p: Mapping[str, float]) -> dict[str, float]:
        linear = {"ms": p["ms"], "mu": p["mu"] + p["m_rack"], "k": p["k"], "c": p["c"], "kt": p["kt"],
                  "b": train_inertance(p)}
        frame = self.linear.simulate_many(pd.DataFrame([linear]))
        return {name: float(frame[name].iloc[0]) for name in ("h2_zs_acc", "h2_tire_load", "h2_suspension_deflection")}

    # ------------------------------------------------------------------ the Simulator protocol

    def simulate(self, params: Mapping[str, float] | None = None, path: str = "params") -> SimResult:
        full = {k: float(v[0]) for k, v in self.validate_params(dict(params or {}), path).items()}
        outputs, extra = self._integrate(full)
        notes = (f"Radau at rtol {self.rtol:g}: {extra['n_rhs']} right-hand-side calls, {extra['n_lu']} LU "
                 "factorisations",)
        return SimResult(params=full, metrics=self._metrics(outputs, extra, full), time=self.grid.times,
                         outputs=outputs, notes=notes)

    def simulate_many(self, table: pd.DataFrame, path: str = "params") -> pd.DataFrame:
        frame = table if isinstance(table, pd.DataFrame) else pd.DataFrame(table)
        rows = []
        for _, row in frame.iterrows():
            full = {k: float(v[0]) for k, v in self.validate_params(row.to_dict(), path).items()}
            outputs, extra = self._integrate(full)
            rows.append(self._metrics(outputs, extra, full))
        return pd.DataFrame(rows, index=frame.index)

    # ------------------------------------------------------------------ calculation verification

    def convergence(self, params: Mapping[str, float] | None = None,
                    tolerances: tuple[float, ...] = (1e-3, 1e-4, 1e-5, 1e-6, 1e-7),
                    reference_rtol: float = 1e-10, map_levels: Callable | None = None) -> dict[str, Any]:
        """Calculation verification: the RMS metrics at each tolerance against a reference
        solution, and the observed order ``d log(error) / d log(rtol)`` (1 means the error
        follows the tolerance, as an error-controlled integrator should).

        Errors are relative to each metric's reference value's size plus 1e-12 (RMS values
        are positive and far from zero for any excited car).

        ``map_levels(fn, tasks)`` runs the integrations, which are independent of one another
        (``fn(*task)`` for each task, yielding ``(index, result)`` as an executor's ``map``
        does: a study's workers run them side by side); default one after another, here.
        """
        full = {k: float(v[0]) for k, v in self.validate_params(dict(params or {})).items()}
        tasks = [(self, full, rtol) for rtol in (reference_rtol, *tolerances)]
        runs: dict[int, tuple[dict[str, float], int]] = dict(
            map_levels(_convergence_level, tasks) if map_levels is not None
            else ((i, _convergence_level(*task)) for i, task in enumerate(tasks)))
        reference = runs[0][0]
        rows = []
        for i, rtol in enumerate(tolerances, start=1):
            values, n_rhs = runs[i]
            errors = {n: abs(values[n] - reference[n]) / (abs(reference[n]) + 1e-12) for n in _CONVERGENCE_METRICS}
            rows.append({"rtol": rtol, "n_rhs": n_rhs, "errors": errors, "max_error": max(errors.values())})
        x = np.log10([r["rtol"] for r in rows])
        y = np.log10([max(r["max_error"], 1e-16) for r in rows])
        order = float(np.polyfit(x, y, 1)[0]) if len(rows) >= 2 else None
        return {"reference_rtol": reference_rtol, "reference": reference, "levels": rows, "observed_order": order,
                "solver": "Radau IIA (order 5)"}


#: The metrics :meth:`QuarterCarMechanism.convergence` follows.
_CONVERGENCE_METRICS = ("rms_zs", "rms_tire_deflection", "rms_suspension_deflection", "rms_inerter_force")


def _convergence_level(simulator: QuarterCarMechanism, full: Mapping[str, float],
                       rtol: float) -> tuple[dict[str, float], int]:
    """One level of :meth:`QuarterCarMechanism.convergence`: the metrics it follows at
    ``rtol`` and the right-hand sides evaluated (a module function, so workers can run it)."""
    outputs, extra = simulator._integrate(full, rtol=rtol)  # noqa: SLF001 - the model's own integrator
    return ({n: v for n, v in simulator._metrics(outputs, extra, full).items() if n in _CONVERGENCE_METRICS},  # noqa: SLF001
            extra["n_rhs"])
