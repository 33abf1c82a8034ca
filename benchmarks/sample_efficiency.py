"""Simulations to the optimum: doeflow against SciPy and Optuna on constrained problems.

Problems (every constraint written ``g <= 0``):

* ``gramacy``: min x1 + x2 subject to a sinusoidal and a disc constraint on [0, 1]^2 -
  Gramacy, Gray, Le Digabel, Lee, Ranjan, Wells & Wild, "Modeling an augmented Lagrangian
  for blackbox constrained optimization", Technometrics 58 (2016); optimum 0.5998.
* ``gardner``: min cos(2 x1) cos(x2) + sin(x1) subject to cos(x1) cos(x2) - sin(x1) sin(x2)
  <= 0.5 on [0, 6]^2 - Gardner, Kusner, Xu, Weinberger & Cunningham, "Bayesian
  optimization with inequality constraints", ICML 2014 (simulation 1).
* ``rosen_suzuki``: Hock & Schittkowski problem 43 (Rosen & Suzuki 1965), 4 variables, 3
  quadratic constraints, on [-3, 3]^4; optimum -44 at (0, 1, 2, -1).
* ``flagship_rms_zs`` and ``flagship_rms_tire_deflection``: the flagship study's two
  objectives on its quarter-car simulator (k, c, b, kt over the study's ranges), the stroke
  RMS(suspension deflection) kept within the range its L27 DOE saw.

Each problem's best known value is the literature's where there is one, checked (and for
the others found) by a dense grid (2-D) or a 40-start SLSQP on the function itself (4-D),
done here.  The target is that value plus 0.5 % of the objective's range over the box (from
4096 Sobol points), reached by a point that is feasible on the function.

Methods (several seeds each): doeflow's adaptive infill (its default acquisition, EI x
probability of feasibility, from a (d+1)-point LHS, the fewest that fix a linear trend, on
GPs with an ARD Matern 5/2 kernel (a study's loop's default, ``[optimizer.adaptive]
kernel``), a constant trend and one restart, warm-started each round, their hyperparameters
the mode of the likelihood times Optuna's GP prior (``[optimizer.adaptive] prior = 1``);
``doeflow-adaptive-ml`` fits them by maximum likelihood alone); and
its other acquisitions as
``doeflow-adaptive-exploit`` (the exploitation step every second round),
``doeflow-adaptive-sego``, ``doeflow-adaptive-trust-region`` and ``doeflow-adaptive-hybrid``;
``doeflow-adaptive-trend`` is the default on GPs with ``trend="auto"`` (a quadratic trend
where it predicts its points better left out);
``doeflow-adaptive-lhs-2d1`` is the default from a 2d+1-point LHS, ``doeflow-adaptive-lhs-3``
from a 3-point one (in 2-D the default's), ``doeflow-adaptive-lhs-10`` from 10 points (the
start of Optuna's GP sampler);
``doeflow-adaptive-rbf`` is the default on an RBF kernel, ``doeflow-adaptive-kernel-auto``
on the kernel of the lowest leave-one-out error each round (the fit stage's default);
``doeflow-adaptive-uncapped`` is the default without the collapse check); doeflow's DOE +
quadratic response surface + trust-region
refinement (a face-centred CCD); SciPy SLSQP from random starts with finite differences on
the function; Optuna's TPE and GP samplers with their constraint handling, the GP sampler
also from d + 1 random trials instead of its default 10 (``optuna-gp-startup-d1``: a peer
that starts as doeflow's loop does).  Every call of
the function is one simulation.

``--json`` prints ``{"problems": {NAME: {METHOD: {"median_sims_to_target", "best_feasible",
"target"}}}, "ratio_vs_best_peer": {NAME: value}}``; ``median_sims_to_target`` is null when
fewer than half the seeds reach the target within the budget; ``ratio_vs_best_peer`` is
doeflow adaptive's median over the best non-doeflow method's (lower is better);
``ratio_vs_best_peer_variants`` gives the same for each other acquisition that ran.

``sims_per_seed`` lists each seed's count (null: missed), so runs over other seeds
(``--first-seed``) can be pooled.

Usage: ``python benchmarks/sample_efficiency.py --json [--seeds 3] [--first-seed 0] [--problems a,b]
[--methods m,n] [--stop-at-target]``.
Needs ``pip install optuna torch`` (benchmark-only; torch for Optuna's GP sampler).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import os
import sys
import time
import warnings
from dataclasses import dataclass
from typing import Callable

import numpy as np
import pandas as pd

os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")


@dataclass
class Problem:
    name: str
    bounds: dict[str, tuple[float, float]]
    function: Callable[[np.ndarray], tuple[float, np.ndarray]]  # x -> (f, g) with g <= 0 feasible
    budget: int
    literature: float | None = None

    @property
    def dim(self) -> int:
        return len(self.bounds)


def gramacy(x):
    x1, x2 = x
    g1 = 1.5 - x1 - 2 * x2 - 0.5 * math.sin(2 * math.pi * (x1**2 - 2 * x2))
    g2 = x1**2 + x2**2 - 1.5
    return x1 + x2, np.array([g1, g2])


def gardner(x):
    x1, x2 = x
    return math.cos(2 * x1) * math.cos(x2) + math.sin(x1), np.array([math.cos(x1) * math.cos(x2)
                                                                      - math.sin(x1) * math.sin(x2) - 0.5])


def rosen_suzuki(x):
    x1, x2, x3, x4 = x
    f = x1**2 + x2**2 + 2 * x3**2 + x4**2 - 5 * x1 - 5 * x2 - 21 * x3 + 7 * x4
    g = np.array([
        x1**2 + x2**2 + x3**2 + x4**2 + x1 - x2 + x3 - x4 - 8,
        x1**2 + 2 * x2**2 + x3**2 + 2 * x4**2 - x1 - x4 - 10,
        2 * x1**2 + x2**2 + x3**2 + 2 * x1 - x2 - x4 - 5,
    ])
    return f, g


def flagship(response: str):
    """The flagship's quarter car: one objective, the stroke within the L27 DOE's range."""
    from doeflow.doe import DesignSpace, make_design
    from doeflow.doe.models import PolynomialModel
    from doeflow.doe.space import Factor
    from doeflow.simulators import QuarterCar

    car = QuarterCar(layout="parallel")
    names = ("k", "c", "b", "kt")
    bounds = {"k": (18000.0, 30000.0), "c": (600.0, 1800.0), "b": (5.0, 35.0), "kt": (50000.0, 90000.0)}
    space = DesignSpace(tuple(Factor(n, *bounds[n]) for n in names))
    doe = make_design(space, "L27", model=PolynomialModel("interaction", 4, (0, 1, 2)))
    stroke = car.simulate_many(doe.points.assign(ms=63.0, mu=12.0))["rms_suspension_deflection"]
    lo, hi = float(stroke.min()), float(stroke.max())

    def function(x):
        row = pd.DataFrame([dict(zip(names, x), ms=63.0, mu=12.0)])
        m = car.simulate_many(row).iloc[0]
        s = m["rms_suspension_deflection"]
        scale = hi - lo
        return float(m[response]), np.array([(lo - s) / scale, (s - hi) / scale])

    return bounds, function


class TargetReached(BaseException):
    """Ends a run at its first feasible simulation on target (``--stop-at-target``).

    A BaseException, so the methods' own ``except Exception`` (and Optuna's) let it through.
    """


class Counter:
    """Every call is one simulation; remembers (value, feasible) in call order."""

    def __init__(self, problem: Problem, tolerance: float = 1e-9, stop_at: float | None = None):
        self.problem, self.calls, self.tolerance, self.stop_at = problem, [], tolerance, stop_at

    def __call__(self, x) -> tuple[float, np.ndarray]:
        f, g = self.problem.function(np.asarray(x, dtype=float))
        feasible = bool(np.all(g <= self.tolerance))
        self.calls.append((float(f), feasible, np.asarray(x, dtype=float)))
        if self.stop_at is not None and feasible and f <= self.stop_at and len(self.calls) <= self.problem.budget:
            raise TargetReached
        return f, g

    def best(self) -> float | None:
        feasible = [f for f, ok, _ in self.calls if ok]
        return min(feasible) if feasible else None

    def sims_to(self, target: float) -> int | None:
        for i, (f, ok, _) in enumerate(self.calls):
            if ok and f <= target:
                return i + 1
        return None


# ---------------------------------------------------------------------------- methods


def _space(problem):
    from doeflow.doe import DesignSpace

    return DesignSpace.from_bounds(problem.bounds)


def _frame_function(problem, counter):
    names = list(problem.bounds)

    def simulate(points: pd.DataFrame) -> pd.DataFrame:
        rows = []
        for x in points[names].to_numpy():
            f, g = counter(x)
            rows.append({"f": f, **{f"g{i}": v for i, v in enumerate(g)}})
        return pd.DataFrame(rows)

    return simulate


def doeflow_adaptive(problem: Problem, seed: int, counter: Counter, exploit: bool = False,
                     acquisition: str = "ei", n_initial: int | None = None, trend: str = "constant",
                     uncapped: bool = False, kernel: str = "matern", prior: float = 1.0) -> None:
    from doeflow.doe import make_design
    from doeflow.optimizers import adaptive_infill
    from doeflow.surrogates import GaussianProcessSurrogate

    space = _space(problem)
    simulate = _frame_function(problem, counter)
    # d + 1 points: on these problems the loop does better with them than with 2d + 1 (the
    # simulations an initial design spends are the floor of every median).
    X0 = make_design(space, "lhs", n=n_initial or problem.dim + 1, seed=seed).points
    Y0 = simulate(X0)
    bounds = np.array(list(problem.bounds.values()))

    models: dict[str, GaussianProcessSurrogate] = {}

    def fit(X, Y):  # refitted every round, from the previous round's hyperparameters
        for r in Y.columns:
            model = models.get(r) or GaussianProcessSurrogate(n_restarts_optimizer=1, input_bounds=bounds, trend=trend,
                                                              kernel=kernel, random_state=seed, warm_start=True,
                                                              prior=prior)
            models[r] = model.fit(X, Y[r])
        return dict(models)

    constraints = [(c, None, 0.0) for c in Y0.columns if c != "f"]
    scales = {c: max(float(np.ptp(Y0[c])), 1e-12) for c in Y0.columns}
    adaptive_infill(space, X0, Y0, "f", constraints, fit, simulate, budget=problem.budget - len(X0),
                    acquisition=acquisition, tolerance=0.0, feasibility_tolerance=0.0, scales=scales, seed=seed,
                    exploit=exploit, **({"length_scale_cap": None} if uncapped else {}))


def doeflow_rsm(problem: Problem, seed: int, counter: Counter) -> None:
    from doeflow.doe import make_design
    from doeflow.optimizers import Constraint, Problem as OptProblem, SurrogateResponse, refine
    from doeflow.surrogates import QuadraticSurrogate

    space = _space(problem)
    simulate = _frame_function(problem, counter)
    X = make_design(space, "ccd").points
    Y = simulate(X)
    bounds = np.array(list(problem.bounds.values()))
    names = list(Y.columns)

    def fit(X_, Y_, weights=None):
        return {r: QuadraticSurrogate(form="quadratic", input_bounds=bounds).fit(X_, Y_[r], sample_weight=weights)
                for r in names}

    def problem_for(models):
        cons = tuple(Constraint(SurrogateResponse(c, models[c], space), upper=0.0) for c in names if c != "f")
        return OptProblem(space, SurrogateResponse("f", models["f"], space), cons, problem.name)

    scales = {c: max(float(np.ptp(Y[c])), 1e-12) for c in names}
    try:
        refine(space, X, Y, fit, problem_for, simulate, names, tolerance=0.005, max_iter=8, n_local=problem.dim + 1,
               seed=seed, scales=scales, optimize_options={"n_starts": 8})
    except Exception:  # noqa: BLE001 - a failed route is a result: it did not reach the target
        pass


def scipy_slsqp(problem: Problem, seed: int, counter: Counter) -> None:
    from scipy.optimize import minimize

    rng = np.random.default_rng(seed)
    lows = np.array([b[0] for b in problem.bounds.values()])
    highs = np.array([b[1] for b in problem.bounds.values()])
    span = highs - lows
    cache: dict[bytes, tuple[float, np.ndarray]] = {}

    def evaluate(u):  # coded [0, 1] for a well-scaled finite difference
        key = np.asarray(u).tobytes()
        if key not in cache:
            cache[key] = counter(lows + span * np.clip(u, 0, 1))
        return cache[key]

    while len(counter.calls) < problem.budget:
        start = rng.uniform(0, 1, problem.dim)
        try:
            minimize(lambda u: evaluate(u)[0], start, method="SLSQP", bounds=[(0, 1)] * problem.dim,
                     constraints=[{"type": "ineq", "fun": lambda u: -evaluate(u)[1]}],
                     options={"maxiter": 100, "ftol": 1e-10})
        except Exception:  # noqa: BLE001
            pass


def _optuna(problem: Problem, seed: int, counter: Counter, sampler_name: str, n_startup: int | None = None) -> None:
    """Optuna's sampler ``sampler_name``; ``n_startup`` random trials before the GP's first
    (None: Optuna's default, 10)."""
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    names = list(problem.bounds)

    def objective(trial):
        x = [trial.suggest_float(n, *problem.bounds[n]) for n in names]
        f, g = counter(x)
        trial.set_user_attr("constraints", [float(v) for v in g])
        return f

    constraints = lambda trial: trial.user_attrs["constraints"]  # noqa: E731
    if sampler_name == "tpe":
        sampler = optuna.samplers.TPESampler(seed=seed, constraints_func=constraints)
    else:
        startup = {} if n_startup is None else {"n_startup_trials": n_startup}
        sampler = optuna.samplers.GPSampler(seed=seed, constraints_func=constraints, deterministic_objective=True,
                                            **startup)
    study = optuna.create_study(sampler=sampler)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        study.optimize(objective, n_trials=problem.budget)


METHODS = {
    "doeflow-adaptive": doeflow_adaptive,
    "doeflow-adaptive-exploit": lambda p, s, c: doeflow_adaptive(p, s, c, exploit=True),
    "doeflow-adaptive-sego": lambda p, s, c: doeflow_adaptive(p, s, c, acquisition="sego"),
    "doeflow-adaptive-trust-region": lambda p, s, c: doeflow_adaptive(p, s, c, acquisition="trust-region"),
    "doeflow-adaptive-hybrid": lambda p, s, c: doeflow_adaptive(p, s, c, acquisition="hybrid"),
    # The default acquisition on GPs whose trend is constant or quadratic, by leave-one-out.
    "doeflow-adaptive-trend": lambda p, s, c: doeflow_adaptive(p, s, c, trend="auto"),
    # The default without the collapse check (no second look on capped length scales).
    "doeflow-adaptive-uncapped": lambda p, s, c: doeflow_adaptive(p, s, c, uncapped=True),
    # The default on GPs fitted by maximum likelihood alone (no prior: the default before 2026-12).
    "doeflow-adaptive-ml": lambda p, s, c: doeflow_adaptive(p, s, c, prior=0.0),
    # The default on an RBF kernel instead of Matern 5/2.
    "doeflow-adaptive-rbf": lambda p, s, c: doeflow_adaptive(p, s, c, kernel="rbf"),
    # The default on the fit stage's default kernel choice (Matern 3/2, 5/2 or RBF by leave-one-out, each round).
    "doeflow-adaptive-kernel-auto": lambda p, s, c: doeflow_adaptive(p, s, c, kernel="auto"),
    # The default acquisition from 10 points, Optuna's GP sampler's default start.
    "doeflow-adaptive-lhs-10": lambda p, s, c: doeflow_adaptive(p, s, c, n_initial=10),
    # The default acquisition from the 2d + 1 points of earlier versions of this benchmark.
    "doeflow-adaptive-lhs-2d1": lambda p, s, c: doeflow_adaptive(p, s, c, n_initial=2 * p.dim + 1),
    # Fewer initial points than d + 1 in 4-D: a GP with a constant trend does not need a linear one fixed.
    "doeflow-adaptive-lhs-3": lambda p, s, c: doeflow_adaptive(p, s, c, n_initial=3),
    "doeflow-rsm": doeflow_rsm,
    "scipy-slsqp": scipy_slsqp,
    "optuna-tpe": lambda p, s, c: _optuna(p, s, c, "tpe"),
    "optuna-gp": lambda p, s, c: _optuna(p, s, c, "gp"),
    # Optuna's GP sampler from doeflow's initial design size (d + 1 random trials, not 10): the
    # two loops compared from starts of the same size.
    "optuna-gp-startup-d1": lambda p, s, c: _optuna(p, s, c, "gp", n_startup=p.dim + 1),
}


# ---------------------------------------------------------------------------- reference values


def reference(problem: Problem) -> tuple[float, float]:
    """(best known value, the objective's range over the box)."""
    from scipy.optimize import minimize
    from scipy.stats import qmc

    lows = np.array([b[0] for b in problem.bounds.values()])
    highs = np.array([b[1] for b in problem.bounds.values()])
    sample = lows + (highs - lows) * qmc.Sobol(problem.dim, seed=0).random(4096)
    values = np.array([problem.function(x) for x in sample], dtype=object)
    f = np.array([v[0] for v in values])
    g = np.array([v[1] for v in values])
    f_range = float(np.ptp(f))
    feasible = np.all(g <= 0, axis=1)
    if problem.dim == 2:
        grid = np.stack(np.meshgrid(*[np.linspace(lo, hi, 801) for lo, hi in zip(lows, highs)]), -1).reshape(-1, 2)
        evaluated = [problem.function(x) for x in grid]
        gf = np.array([e[0] for e in evaluated])
        ok = np.array([np.all(e[1] <= 0) for e in evaluated])
        starts = grid[ok][np.argsort(gf[ok])[:20]]
    else:
        starts = list(sample[feasible][np.argsort(f[feasible])[:20]]) + list(
            lows + (highs - lows) * np.random.default_rng(1).uniform(size=(20, problem.dim)))
    best = math.inf
    span = highs - lows
    for start in starts:
        res = minimize(lambda u: problem.function(lows + span * u)[0], (np.asarray(start) - lows) / span,
                       method="SLSQP", bounds=[(0, 1)] * problem.dim,
                       constraints=[{"type": "ineq", "fun": lambda u: -problem.function(lows + span * u)[1]}],
                       options={"maxiter": 300, "ftol": 1e-12})
        value, g_end = problem.function(lows + span * np.clip(res.x, 0, 1))
        if np.all(g_end <= 1e-9) and value < best:
            best = float(value)
    if problem.literature is not None:
        best = min(best, problem.literature) if abs(best - problem.literature) < 1e-3 * f_range else best
    return best, f_range


def problems() -> dict[str, Problem]:
    out = {
        "gramacy": Problem("gramacy", {"x1": (0.0, 1.0), "x2": (0.0, 1.0)}, gramacy, 40, 0.5998),
        "gardner": Problem("gardner", {"x1": (0.0, 6.0), "x2": (0.0, 6.0)}, gardner, 40),
        "rosen_suzuki": Problem("rosen_suzuki", {f"x{i + 1}": (-3.0, 3.0) for i in range(4)}, rosen_suzuki, 80, -44.0),
    }
    for response in ("rms_zs", "rms_tire_deflection"):
        bounds, function = flagship(response)
        out[f"flagship_{response}"] = Problem(f"flagship_{response}", bounds, function, 80)
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--first-seed", type=int, default=0, help="seeds first-seed ... first-seed + seeds - 1")
    parser.add_argument("--problems", default="", help="comma-separated subset")
    parser.add_argument("--methods", default="", help="comma-separated subset")
    parser.add_argument("--stop-at-target", action="store_true",
                        help="end each run at its first feasible simulation on target: the same "
                             "median_sims_to_target (a run's calls before it do not change), in a "
                             "fraction of the time; best_feasible is then that simulation's value")
    args = parser.parse_args()
    chosen = problems()
    for flag, given, valid in (("--problems", args.problems, chosen), ("--methods", args.methods, METHODS)):
        unknown = [name for name in given.split(",") if name and name not in valid]
        if unknown:
            parser.error(f"{flag}: unknown {', '.join(map(repr, unknown))}; valid: {', '.join(valid)}")
    if args.problems:
        chosen = {k: v for k, v in chosen.items() if k in args.problems.split(",")}
    methods = {k: v for k, v in METHODS.items() if not args.methods or k in args.methods.split(",")}
    # Optuna (and PyTorch, for its GP sampler) are this benchmark's own dependencies.
    needs = {"optuna-tpe": ("optuna",), "optuna-gp": ("optuna", "torch"), "optuna-gp-startup-d1": ("optuna", "torch")}
    missing = sorted({module for m in methods for module in needs.get(m, ())
                      if importlib.util.find_spec(module) is None})
    if missing:
        others = ", ".join(k for k in METHODS if k not in needs)
        wanting = [m for m in methods if m in needs]
        parser.error(f"--methods: {', '.join(wanting)} need{'s' if len(wanting) == 1 else ''} {' and '.join(missing)} "
                     f"(pip install optuna torch), or choose --methods among: {others}")
    out: dict = {"problems": {}, "ratio_vs_best_peer": {}, "seeds": args.seeds, "first_seed": args.first_seed,
                 "references": {}, "stop_at_target": args.stop_at_target}
    for name, problem in chosen.items():
        best, f_range = reference(problem)
        target = best + 0.005 * f_range
        out["references"][name] = {"best_known": best, "objective_range": f_range, "literature": problem.literature,
                                   "budget": problem.budget}
        rows = {}
        for method, run in methods.items():
            reached, bests, seconds = [], [], []
            for seed in range(args.first_seed, args.first_seed + args.seeds):
                counter = Counter(problem, stop_at=target if args.stop_at_target else None)
                start = time.perf_counter()
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    try:
                        run(problem, seed, counter)
                    except TargetReached:
                        pass
                seconds.append(time.perf_counter() - start)
                counter.calls = counter.calls[: problem.budget]  # what the budget allowed
                reached.append(counter.sims_to(target))
                bests.append(counter.best())
            hits = sorted(r for r in reached if r is not None)
            # The median over seeds, a miss counting as worse than any hit.
            ordered = hits + [math.inf] * (len(reached) - len(hits))
            median = ordered[(len(ordered) - 1) // 2] if len(ordered) % 2 else 0.5 * (
                ordered[len(ordered) // 2 - 1] + ordered[len(ordered) // 2])
            feasible_bests = [b for b in bests if b is not None]
            rows[method] = {"median_sims_to_target": None if not math.isfinite(median) else median,
                            "best_feasible": float(np.median(feasible_bests)) if feasible_bests else None,
                            "target": target, "reached": f"{len(hits)}/{len(reached)}",
                            "sims_per_seed": reached,
                            "seconds_per_run": round(float(np.mean(seconds)), 2)}
            print(f"{name} {method}: {rows[method]}", file=sys.stderr)
        out["problems"][name] = rows
        peers = [r["median_sims_to_target"] for m, r in rows.items() if not m.startswith("doeflow")
                 and r["median_sims_to_target"] is not None]
        ours = rows.get("doeflow-adaptive", {}).get("median_sims_to_target")
        out["ratio_vs_best_peer"][name] = (None if ours is None or not peers else round(ours / min(peers), 3))
        # The same ratio for doeflow's other acquisitions (doeflow-adaptive is the default, "ei").
        for method, row in rows.items():
            if method.startswith("doeflow-adaptive-") and row["median_sims_to_target"] is not None and peers:
                out.setdefault("ratio_vs_best_peer_variants", {}).setdefault(method, {})[name] = round(
                    row["median_sims_to_target"] / min(peers), 3)
    print(json.dumps(out) if args.json else json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
