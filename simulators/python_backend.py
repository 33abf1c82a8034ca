"""Any Python function as a simulator: ``model = "python:package.module:function"``.

The function takes a dict of parameter values and returns a dict of metrics.  If the
function (or its module) defines ``PARAMETERS`` (a mapping of name -> default), the names
are checked and the defaults filled in; otherwise every name is accepted.
"""

from __future__ import annotations

import ast
import importlib
import importlib.util
import inspect
import math
import os
import sys
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np
import pandas as pd

from doeflow.errors import ConfigError, SimulationError
from doeflow.simulators.base import (RESERVED_NAMES, ParameterSpec, SimResult, reserved_reason,
                                    validate_parameter_table)
from doeflow.validation import join_path

__all__ = ["PythonSimulator", "load_function"]


def load_function(address: str, field: str = "simulator.model") -> Callable[[dict[str, float]], Mapping[str, float]]:
    """Import ``package.module:function`` (the part after ``python:``)."""
    module_name, sep, attribute = address.partition(":")
    if not sep or not module_name or not attribute:
        raise ConfigError(f"{field}: expected 'python:package.module:function', got 'python:{address}'")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise ConfigError(f"{field}: cannot import module {module_name!r} ({exc})") from None
    target: Any = module
    for part in attribute.split("."):
        if not hasattr(target, part):
            raise ConfigError(f"{field}: module {module_name!r} has no attribute {attribute!r}")
        target = getattr(target, part)
    if not callable(target):
        raise ConfigError(f"{field}: {address!r} is not callable")
    try:
        signature = inspect.signature(target)
    except (TypeError, ValueError):  # some builtins have none: let the call decide
        return target
    try:
        signature.bind({})
    except TypeError:
        # Caught here, a wrong signature is one input error; at run time it would fail every point.
        raise ConfigError(f"{field}: {attribute}{signature} cannot be called with one dict of parameter "
                          f"values, as a python: model is (def {attribute.rsplit('.', 1)[-1]}(params): "
                          f"return {{'metric': ...}})") from None
    return target


def _imported_names(tree: ast.AST, package: str) -> list[str]:
    """Every module name a module's code imports (anywhere in it, also inside functions),
    relative imports made absolute from ``package``; for ``from M import N``, both M and M.N
    (N may be a submodule)."""
    names: list[str] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names += [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".") if package else []
                parts = parts[:len(parts) - (node.level - 1)] if node.level > 1 else parts
                base = ".".join(parts + ([node.module] if node.module else []))
            names += [base] + [f"{base}.{alias.name}" if base else alias.name for alias in node.names]
    return [name for name in names if name]


def _local_modules(module) -> list[Path]:
    """The files of the modules the model's module imports from its own folder, and those
    they import, read from the code (not from what happens to be imported at the time).

    The folder is the one the model's top package (or module) lies in: ``import helper``
    beside the model, or ``from .tyre import ...`` in its package.  Installed packages are
    not in it, so they are not the model's.
    """
    own = getattr(module, "__file__", None)
    if not own or not own.endswith(".py"):
        return []
    own_path = Path(own).resolve()
    depth = module.__name__.count(".") + (own_path.name == "__init__.py")
    if depth >= len(own_path.parents):  # a module whose name does not follow its path
        return []
    root = own_path.parents[depth]
    seen, todo = {own_path}, [(own_path, module.__name__)]
    while todo:
        path, name = todo.pop()
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        try:
            tree = ast.parse(path.read_bytes())
        except (OSError, SyntaxError, ValueError):
            continue
        for dotted in _imported_names(tree, package):
            parts = dotted.split(".")
            for i in range(1, len(parts) + 1):  # the packages on the way, then the module
                stem = root.joinpath(*parts[:i])
                for candidate in (stem.parent / f"{stem.name}.py", stem / "__init__.py"):
                    if candidate.is_file() and (resolved := candidate.resolve()) not in seen:
                        seen.add(resolved)
                        todo.append((resolved, ".".join(parts[:i])))
    seen.discard(own_path)
    return sorted(seen)


def _data_files(module, function, field: str) -> list[tuple[str, bytes]]:
    """The data files the model declares it reads (``DATA_FILES``, a list of paths relative
    to its module's folder, on the function or the module), with their contents."""
    declared = getattr(function, "DATA_FILES", None) or getattr(module, "DATA_FILES", None) or ()
    if not isinstance(declared, (list, tuple)) or not all(isinstance(n, (str, os.PathLike)) for n in declared):
        raise ConfigError(f"{field}: DATA_FILES must be a list of file paths, got {declared!r}")
    path = getattr(module, "__file__", None)
    folder = Path(path).resolve().parent if path else Path.cwd()
    files = []
    for name in declared:
        try:
            files.append((str(name), (folder / name).read_bytes()))
        except OSError as exc:
            raise ConfigError(f"{field}: the data file {name!r} the model declares (DATA_FILES) cannot be read "
                              f"({folder / name}: {exc.strerror or exc})") from None
    return files


def _source_digest(module, function, field: str = "simulator.model") -> str:
    """SHA-256 of the model's module file (or, without a file, of the function's source),
    of every module it imports from its own folder (:func:`_local_modules`) and of the data
    files it declares (:func:`_data_files`): a model split over several files changes its
    points' keys when any of them is edited.  A model of one file keeps the digest of that
    file alone."""
    import hashlib

    path = getattr(module, "__file__", None)
    try:
        data = Path(path).read_bytes() if path else inspect.getsource(function).encode()
    except (OSError, TypeError):
        data = repr(function).encode()
    digest = hashlib.sha256(data)
    if path:
        root = Path(path).resolve().parent
        for helper in _local_modules(module):
            try:
                content = helper.read_bytes()
            except OSError:
                continue
            name = os.path.relpath(helper, root)
            digest.update(b"\0" + name.encode() + b"\0" + content)
    for name, content in _data_files(module, function, field):
        digest.update(b"\0data\0" + name.encode() + b"\0" + content)
    return digest.hexdigest()[:16]


#: The source digest (:func:`_source_digest`) of each python: model's module as this process
#: imported it.
_IMPORTED: dict[str, str] = {}


def _import_afresh(module) -> None:
    """Forget ``module`` and the modules it imports from its own folder, so that the next
    import reads their files again (and not a bytecode cache written in the same second as
    an edit of the same size, which Python's mtime check would take for current)."""
    files = {str(path) for path in [Path(module.__file__).resolve(), *_local_modules(module)]} \
        if getattr(module, "__file__", None) else set()
    for name, loaded in list(sys.modules.items()):
        path = getattr(loaded, "__file__", None)
        if loaded is module or (path and str(Path(path).resolve()) in files):
            del sys.modules[name]
    for path in files:
        try:
            Path(importlib.util.cache_from_source(path)).unlink(missing_ok=True)
        except (OSError, ValueError, NotImplementedError):
            pass
    importlib.invalidate_caches()


class PythonSimulator:
    """Wrap ``function(params: dict) -> dict`` as a :class:`~simulators.base.Simulator`.

    A process that builds the model again after its files changed (a worker of an external
    Dask cluster that outlives an edit, a second study in one interpreter) imports them
    afresh, so the code it runs is the code the points' digest names.

    Parameters
    ----------
    address : str
        ``package.module:function``.
    """

    #: What follows ``python:`` in a model's name (error messages list it).
    ADDRESS = "pkg.module:function"

    @classmethod
    def from_address(cls, address: str, names: dict[str, str] | None = None, **settings: Any) -> PythonSimulator:
        """The backend for ``python:ADDRESS``; a Python model takes no simulator settings."""
        for key in settings:
            raise ConfigError(f"{(names or {}).get(key, f'simulator.{key}')}: does not apply to a python: model")
        return cls(address, field=(names or {}).get("model", "simulator.model"))

    def __init__(self, address: str, field: str = "simulator.model") -> None:
        self.address = address
        self.model = f"python:{address}"
        module_name = address.partition(":")[0]
        self.function = load_function(address, field)
        module = importlib.import_module(module_name)
        self.source_sha256 = _source_digest(module, self.function, field)
        if _IMPORTED.setdefault(module_name, self.source_sha256) != self.source_sha256:
            # This process imported the model before its files changed (an external Dask
            # cluster's worker, a second study in one interpreter): its code in memory is
            # not the files' the digest says, so it is imported afresh.
            _import_afresh(module)
            self.function = load_function(address, field)
            module = importlib.import_module(module_name)
            self.source_sha256 = _IMPORTED[module_name] = _source_digest(module, self.function, field)
        declared = getattr(self.function, "PARAMETERS", None) or getattr(module, "PARAMETERS", None)
        self._parameters = (
            {name: ParameterSpec(name, float(default)) for name, default in dict(declared).items()}
            if declared
            else {}
        )

    @property
    def parameters(self) -> dict[str, ParameterSpec]:
        return dict(self._parameters)

    @property
    def metric_names(self) -> tuple[str, ...]:
        return tuple(getattr(self.function, "METRICS", ()))

    @property
    def layout(self) -> None:
        return None

    def defaults(self) -> dict[str, float]:
        return {n: s.default for n, s in self._parameters.items() if s.default is not None}

    def settings(self) -> dict[str, Any]:
        # The source's hash is part of every point's cache key: after an edit of the model,
        # its points are simulated again instead of being mixed with the old ones.
        return {"model": self.model, "source_sha256": self.source_sha256}

    def validate_params(self, params: Mapping[str, Any], path: str = "params") -> dict[str, np.ndarray]:
        if self._parameters:
            return validate_parameter_table(params, self._parameters, path)
        out = {}
        for name, value in params.items():
            try:
                arr = np.atleast_1d(np.asarray(value, dtype=float))
            except (TypeError, ValueError):
                raise ConfigError(f"{join_path(path, name)}: expected a number, got {value!r}") from None
            if not np.all(np.isfinite(arr)):
                raise ConfigError(f"{join_path(path, name)}: must be finite")
            out[name] = arr
        return out

    def _call(self, params: dict[str, float]) -> dict[str, float]:
        try:
            result = self.function(dict(params))
        except Exception as exc:  # the user's code: report, never crash the study
            raise SimulationError(f"{self.model} failed at {params}: {type(exc).__name__}: {exc}") from exc
        if not isinstance(result, Mapping):
            raise SimulationError(f"{self.model} returned {type(result).__name__}, expected a dict of metrics")
        metrics = {}
        for key, value in result.items():
            if key in RESERVED_NAMES:
                raise SimulationError(f"{self.model}: a metric may not be named {key!r} {reserved_reason()}; rename it")
            try:
                if isinstance(value, (str, bytes)):  # text that reads as a number hides a model's fault
                    raise TypeError
                number = float(value)
            except (TypeError, ValueError):
                raise SimulationError(f"{self.model}: metric {key!r} is not a number ({value!r})") from None
            if math.isnan(number):  # an infinite value is an answer, which a study refuses where it models it
                raise SimulationError(f"{self.model}: metric {key!r} is nan at {params}")
            metrics[str(key)] = number
        return metrics

    def simulate(self, params: Mapping[str, float] | None = None, path: str = "params") -> SimResult:
        full = {k: float(v[0]) for k, v in self.validate_params(dict(params or {}), path).items()}
        return SimResult(params=full, metrics=self._call(full))

    def simulate_many(self, table: pd.DataFrame, path: str = "params") -> pd.DataFrame:
        frame = table if isinstance(table, pd.DataFrame) else pd.DataFrame(table)
        rows = []
        defaults = self.defaults()
        for _, row in frame.iterrows():
            params = {**defaults, **{k: float(v) for k, v in row.items()}}
            rows.append(self._call(params))
        return pd.DataFrame(rows, index=frame.index)
