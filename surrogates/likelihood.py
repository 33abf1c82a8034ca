"""The Gaussian process's hyperparameter search: maximum likelihood, or a posterior mode.

:class:`LikelihoodSearch` is the ``optimizer`` doeflow hands scikit-learn's
``GaussianProcessRegressor``.  With ``prior = 0`` it maximises the log marginal likelihood
exactly as scikit-learn's own L-BFGS-B branch does.  With ``prior = w > 0`` it maximises

    log p(y | theta) + w log p(theta),

``log p(theta)`` the prior of Optuna's GP sampler on inputs scaled to ``[0, 1]`` and targets
normalised to unit variance (``optuna/_gp/prior.py``): per length scale ``l`` (in units of its
factor's range) ``-0.1 (l^2 + 1 / l^2)``, which favours ``l`` near 1 (the box's size), and on
the signal variance ``s`` a Gamma(2, 1) density, ``log s - s``.  Both are written in the
hyperparameters themselves (no Jacobian of the log transform, as Optuna does).  On a handful of
points the likelihood alone often puts a length scale at a bound (a factor taken as flat, or as
noise); the prior keeps it near the box's size until the data say otherwise, and its weight
fades as points accumulate.  The noise level and a trend's parameters have no prior.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
from scipy.optimize import minimize as scipy_minimize

__all__ = ["LikelihoodSearch", "is_signal_variance", "log_prior", "prior_layout"]


def is_signal_variance(name: str) -> bool:
    """Whether the kernel hyperparameter ``name`` (scikit-learn's path, ``k1__constant_value``)
    is the stationary part's signal variance.

    doeflow's kernels put the stationary part first in every sum (``k1`` all the way), so its
    variance is the ``constant_value`` whose path is all ``k1``; a trend's amplitude is not.
    """
    parts = name.split("__")
    return parts[-1] == "constant_value" and all(p == "k1" for p in parts[:-1])


def prior_layout(kernel) -> tuple[int | None, tuple[int, ...]]:
    """Where the prior applies in ``kernel.theta``: (the signal variance's index or None,
    the length scales' indices)."""
    signal, lengths, index = None, [], 0
    for hyperparameter in kernel.hyperparameters:
        if hyperparameter.fixed:
            continue  # not in theta
        size = hyperparameter.n_elements
        if hyperparameter.name.split("__")[-1] == "length_scale":
            lengths.extend(range(index, index + size))
        elif is_signal_variance(hyperparameter.name):
            signal = index
        index += size
    return signal, tuple(lengths)


def log_prior(theta: np.ndarray, signal: int | None, lengths: Sequence[int]) -> tuple[float, np.ndarray]:
    """The log prior (module docstring) at ``theta`` (log hyperparameters, scikit-learn's) and
    its gradient with respect to ``theta``."""
    theta = np.asarray(theta, dtype=float)
    gradient = np.zeros_like(theta)
    index = np.asarray(lengths, dtype=int)
    up, down = np.exp(2.0 * theta[index]), np.exp(-2.0 * theta[index])  # l^2 and 1 / l^2
    value = -0.1 * float(np.sum(up + down))
    gradient[index] = -0.2 * (up - down)
    if signal is not None:
        s = float(np.exp(theta[signal]))
        value += theta[signal] - s
        gradient[signal] = 1.0 - s
    return value, gradient


class LikelihoodSearch:
    """scikit-learn's search of the log marginal likelihood (its own L-BFGS-B call, one per
    start), remembering how each start ended; with ``prior > 0``, of the log posterior.

    scikit-learn warns about every start that stops early, also where another start's
    hyperparameters are the ones kept; a start that stopped early matters only when it is
    the one kept, and no other start reached the same likelihood, so
    :meth:`kept_start_warning` says only that.

    Parameters
    ----------
    prior : float, default=0.0
        The prior's weight ``w`` (module docstring); 0 is maximum likelihood.
    layout : (int or None, tuple of int), default=(None, ())
        :func:`prior_layout` of the kernel searched.

    Attributes
    ----------
    starts : list of (float, int, str, int)
        Per start, in scikit-learn's order (the kernel's own hyperparameters, then the
        random restarts): the negative log marginal likelihood (with a prior, the negative
        log posterior) reached, L-BFGS-B's status (0: converged), its message and its iterations.
    """

    def __init__(self, prior: float = 0.0, layout: tuple[int | None, tuple[int, ...]] = (None, ())) -> None:
        self.prior = float(prior)
        self.layout = layout
        self.starts: list[tuple[float, int, str, int]] = []

    def __call__(self, obj_func, initial_theta, bounds):
        objective = obj_func
        if self.prior > 0.0:
            def objective(theta):  # noqa: E306 - minimised: -(log likelihood + w log prior)
                value, gradient = obj_func(theta)
                prior, prior_gradient = log_prior(theta, *self.layout)
                return value - self.prior * prior, gradient - self.prior * prior_gradient
        # Exactly GaussianProcessRegressor._constrained_optimization's "fmin_l_bfgs_b" branch.
        result = scipy_minimize(objective, initial_theta, method="L-BFGS-B", jac=True, bounds=bounds)
        message = result.message.decode("latin1") if isinstance(result.message, bytes) else str(result.message)
        self.starts.append((float(result.fun), int(result.status), message, int(result.nit)))
        return result.x, result.fun

    #: Two starts whose log marginal likelihoods differ by less than this (nats: a likelihood
    #: ratio of 1.01) found the same maximum, whether or not their line searches converged.
    AGREEING_NATS = 0.01

    def kept_start_warning(self) -> str | None:
        """That the start whose hyperparameters scikit-learn kept (the lowest value, the first
        of equals) did not converge, in plain words; None when it did.

        Also None where another start, from other hyperparameters, ended within
        :attr:`AGREEING_NATS` of it: on a likelihood whose numerical noise ends every line
        search (noise-free data, a flat top), starts that agree have found its maximum.
        """
        if not self.starts:
            return None
        values = np.array([start[0] for start in self.starts])
        kept = int(np.argmin(values))
        _, status, message, _ = self.starts[kept]
        if status == 0:
            return None
        others = np.delete(values, kept)
        if others.size and float(np.min(others - values[kept])) < self.AGREEING_NATS:
            return None
        text = message.strip().rstrip(":.").strip()  # SciPy's "ABNORMAL: "
        reason = f"status {status}" + (f", {text}" if text else "")
        return (f"the hyperparameter search (L-BFGS-B) ended without converging ({reason}) at the hyperparameters "
                "the fit keeps, which may fall short of the likelihood's maximum (more starts: "
                "[surrogates.gp] n_restarts_optimizer)")
