"""Road profiles: the vertical displacement under a tyre as a function of time.

Every road samples itself on the simulation grid as a pair ``(u_plus, u_minus)``: the
right and left limits at each sample.  They differ only where the profile jumps (an ideal
step), which lets the first-order-hold discretisation treat a step at a sample instant
exactly instead of smearing it over one interval.

Kinds (registry :data:`ROADS`): ``half-sine``, ``cosine``, ``step``, ``sine-sweep``,
``iso8608`` and ``csv``.
"""

from __future__ import annotations

import csv as _csv
import hashlib
import io
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, ClassVar, Literal, Mapping

import numpy as np

from doeflow.errors import ConfigError
from doeflow.registry import Registry
from doeflow.validation import FieldError, from_mapping, join_path

__all__ = [
    "ROADS",
    "Road",
    "Flat",
    "HalfSine",
    "Cosine",
    "Step",
    "SineSweep",
    "Iso8608",
    "CsvRoad",
    "make_road",
    "refuse_level",
    "ISO8608_GD0",
    "iso8608_kappa",
]

ROADS = Registry("road kind")

#: ISO 8608 geometric-mean displacement PSD Gd(n0) per class, m^3, at n0 = 0.1 cycle/m.
ISO8608_GD0 = {c: 16e-6 * 4.0**i for i, c in enumerate("ABCDEFGH")}
ISO8608_N0 = 0.1


def iso8608_kappa(road_class: str) -> float:
    """Two-sided ``kappa`` (m^3/cycle) of ``Phi(n) = kappa |n|^-2`` for an ISO class.

    ISO 8608 gives the one-sided ``Gd(n) = Gd(n0) (n/n0)^-2``; the two-sided spectrum is
    half of it, so ``kappa = Gd(n0) n0^2 / 2``.
    """
    return ISO8608_GD0[road_class] * ISO8608_N0**2 / 2.0


def _positive(name: str, value: float) -> None:
    if not value > 0:
        raise FieldError(name, f"must be > 0, got {value:g}")


def _nonnegative(name: str, value: float) -> None:
    if not value >= 0:
        raise FieldError(name, f"must be >= 0, got {value:g}")


def _finite(name: str, value: float) -> None:
    if not math.isfinite(value):
        raise FieldError(name, f"must be finite, got {value!r}")


@dataclass(frozen=True)
class Road:
    """Base class: subclasses are frozen dataclasses whose fields are the settings."""

    name: ClassVar[str] = ""  # set by ROADS.register

    @property
    def kind(self) -> str:
        return type(self).name

    def sample(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Right and left limits of the profile at the times ``t``."""
        values = self.height_at(t)
        return values, values

    def height_at(self, t: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def settings(self) -> dict[str, Any]:
        """The road as a plain dict (``kind`` first), for JSON and tracking."""
        return {"kind": self.kind, **asdict(self)}

    @property
    def file_sha256(self) -> str | None:
        """The SHA-256 of the file the profile is read from (None: the road has no file).

        A model's settings carry it, so it is in every point's key: after the file is
        edited, ``--resume`` simulates again instead of reusing the old profile's points.
        """
        return None


@ROADS.register("flat")
@dataclass(frozen=True)
class Flat(Road):
    """A level road (no input)."""

    def height_at(self, t):
        return np.zeros(np.shape(t))


@dataclass(frozen=True)
class _Bump(Road):
    """A single bump of ``height`` over ``duration`` seconds from ``start``; zero elsewhere."""

    height: float = 0.05
    duration: float = 0.09
    start: float = 1.0

    def __post_init__(self) -> None:
        _finite("height", self.height)
        _positive("duration", self.duration)
        _nonnegative("start", self.start)

    def shape(self, phase: np.ndarray) -> np.ndarray:
        """The bump at ``phase`` in [0, 1] (fraction of its duration), for height 1."""
        raise NotImplementedError

    def height_at(self, t):
        tau = np.asarray(t, dtype=float) - self.start
        inside = (tau >= 0) & (tau <= self.duration)
        return np.where(inside, self.height * self.shape(np.clip(tau, 0, self.duration) / self.duration), 0.0)


@ROADS.register("half-sine")
@dataclass(frozen=True)
class HalfSine(_Bump):
    """A bump ``height sin(pi tau / duration)`` for ``0 <= tau <= duration``."""

    def shape(self, phase):
        return np.sin(np.pi * phase)


@ROADS.register("cosine")
@dataclass(frozen=True)
class Cosine(_Bump):
    """A smooth bump ``height (1 - cos(2 pi tau / duration)) / 2``."""

    def shape(self, phase):
        return 0.5 * (1 - np.cos(2 * np.pi * phase))


@ROADS.register("step")
@dataclass(frozen=True)
class Step(Road):
    """A step of ``height`` at ``start``; ``ramp > 0`` spreads it linearly over ``ramp`` s.

    An ideal step (``ramp = 0``) jumps at the first sample at or after ``start``.
    """

    height: float = 0.1
    start: float = 1.0
    ramp: float = 0.0

    def __post_init__(self) -> None:
        _finite("height", self.height)
        _nonnegative("start", self.start)
        _nonnegative("ramp", self.ramp)

    def height_at(self, t):
        t = np.asarray(t, dtype=float)
        if self.ramp == 0:
            return np.where(t >= self.start - 1e-12, self.height, 0.0)
        return self.height * np.clip((t - self.start) / self.ramp, 0.0, 1.0)

    def sample(self, t):
        plus = self.height_at(t)
        if self.ramp > 0:
            return plus, plus
        minus = plus.copy()
        jump = np.flatnonzero(np.diff(plus) != 0)
        minus[jump + 1] = plus[jump]  # the left limit at the jump is the value before it
        return plus, minus


@ROADS.register("sine-sweep")
@dataclass(frozen=True)
class SineSweep(Road):
    """A swept sine from ``f_start`` to ``f_end`` Hz over ``duration`` seconds."""

    amplitude: float = 0.01
    f_start: float = 0.5
    f_end: float = 20.0
    start: float = 0.0
    duration: float = 5.0
    law: Literal["linear", "log"] = "linear"

    def __post_init__(self) -> None:
        _finite("amplitude", self.amplitude)
        _positive("f_start", self.f_start)
        _positive("f_end", self.f_end)
        _nonnegative("start", self.start)
        _positive("duration", self.duration)
        if self.law not in ("linear", "log"):
            raise FieldError("law", f"unknown value {self.law!r}; valid: linear, log")

    def height_at(self, t):
        tau = np.asarray(t, dtype=float) - self.start
        inside = (tau >= 0) & (tau <= self.duration)
        tau = np.clip(tau, 0, self.duration)
        f0, f1, T = self.f_start, self.f_end, self.duration
        if self.law == "linear" or f0 == f1:
            phase = 2 * np.pi * (f0 * tau + (f1 - f0) * tau**2 / (2 * T))
        else:
            rate = math.log(f1 / f0) / T
            phase = 2 * np.pi * f0 * (np.exp(rate * tau) - 1) / rate
        return np.where(inside, self.amplitude * np.sin(phase), 0.0)


@ROADS.register("iso8608")
@dataclass(frozen=True)
class Iso8608(Road):
    """A random road of an ISO 8608 class by harmonic superposition.

    ``h(x) = sum_i sqrt(2 Gd(n_i) dn) cos(2 pi n_i x + theta_i)`` with ``x = speed t``,
    ``n_i`` equally spaced on ``[n_min, n_max]`` cycle/m, ``Gd(n) = Gd(n0) (n0/n)^2`` the
    class's geometric-mean one-sided spectrum and phases ``theta_i`` uniform from ``seed``.
    Its two-sided equivalent is ``kappa |n|^-2`` with :attr:`kappa`.
    """

    field_aliases: ClassVar[dict[str, str]] = {"class": "road_class"}

    road_class: str = "C"
    speed: float = 25.0
    seed: int = 0
    n_min: float = 0.011
    n_max: float = 2.83
    n_waves: int = 1000

    def __post_init__(self) -> None:
        if self.road_class not in ISO8608_GD0:
            raise FieldError("class", f"unknown value {self.road_class!r}; valid: {', '.join(ISO8608_GD0)}")
        _positive("speed", self.speed)
        _positive("n_min", self.n_min)
        if not self.n_max > self.n_min:
            raise FieldError("n_max", f"must be > n_min ({self.n_min:g}), got {self.n_max:g}")
        if self.n_waves < 1:
            raise FieldError("n_waves", f"must be >= 1, got {self.n_waves}")

    @property
    def kappa(self) -> float:
        return iso8608_kappa(self.road_class)

    def harmonics(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Spatial frequencies (cycle/m), amplitudes (m) and phases (rad)."""
        dn = (self.n_max - self.n_min) / self.n_waves
        n = self.n_min + (np.arange(self.n_waves) + 0.5) * dn
        gd = ISO8608_GD0[self.road_class] * (ISO8608_N0 / n) ** 2
        amplitude = np.sqrt(2 * gd * dn)
        phase = np.random.default_rng(self.seed).uniform(0, 2 * np.pi, self.n_waves)
        return n, amplitude, phase

    def height_at(self, t):
        n, amplitude, phase = self.harmonics()
        x = self.speed * np.asarray(t, dtype=float)
        out = np.zeros(x.shape)
        for lo in range(0, n.size, 256):  # bounded memory for long records
            hi = lo + 256
            out += np.cos(2 * np.pi * np.multiply.outer(x, n[lo:hi]) + phase[lo:hi]) @ amplitude[lo:hi]
        return out

    def settings(self):
        data = super().settings()
        data["class"] = data.pop("road_class")
        return data


@ROADS.register("csv")
@dataclass(frozen=True)
class CsvRoad(Road):
    """A measured profile: a CSV file with columns ``time`` and ``height``.

    Linear interpolation between rows; before the first row and after the last the
    profile holds the end values.
    """

    path: str = ""

    def __post_init__(self) -> None:
        if not self.path:
            raise FieldError("path", "a CSV file with columns time, height is required")
        # Read once, on construction: a bad file is an input error, and the profile
        # simulated is the one whose digest the points' keys hold.
        file = Path(self.path)
        if not file.is_file():
            raise FieldError("path", f"no such file: {self.path}")
        content = file.read_bytes()
        object.__setattr__(self, "_profile", self._parse(content.decode("utf-8-sig", errors="replace")))
        object.__setattr__(self, "_sha256", hashlib.sha256(content).hexdigest())

    @property
    def file_sha256(self) -> str:
        return self._sha256

    def _parse(self, text: str) -> tuple[np.ndarray, np.ndarray]:
        reader = _csv.DictReader(io.StringIO(text, newline=""))
        if reader.fieldnames is None or not {"time", "height"} <= set(reader.fieldnames):
            raise FieldError("path", f"{self.path} needs the columns time, height")
        try:
            rows = [(float(r["time"]), float(r["height"])) for r in reader]
        except (TypeError, ValueError) as exc:
            raise FieldError("path", f"{self.path}: non-numeric value ({exc})") from None
        if len(rows) < 2:
            raise FieldError("path", f"{self.path} needs at least two rows")
        data = np.asarray(rows)
        if not np.all(np.isfinite(data)):
            raise FieldError("path", f"{self.path} holds a non-finite value")
        if np.any(np.diff(data[:, 0]) <= 0):
            raise FieldError("path", f"{self.path}: time must increase strictly")
        return data[:, 0], data[:, 1]

    def height_at(self, t):
        time, height = self._profile
        return np.interp(np.asarray(t, dtype=float), time, height)


def refuse_level(road: Road, t_end: float, path: str = "road", t_end_path: str = "t_end") -> None:
    """Raise :class:`ConfigError` for ``road``, level over the whole simulated window ``[0, t_end]``.

    The caller has found the road's samples all zero.  A ``flat`` road is meant to be level
    (for the H2 indices alone); any other kind that is level there (a bump or step that
    starts at or after ``t_end``, or one of no height) would leave every time-domain metric
    at exactly 0, and a study would fit and optimise zeros.
    """
    if isinstance(road, Flat):
        return
    start, height = getattr(road, "start", None), getattr(road, "height", None)
    if start is not None and start >= t_end:
        field, why = join_path(path, "start"), f"{start:g} s is not before {t_end_path} = {t_end:g} s"
        fix = f"start it before {t_end_path}"
    elif height == 0:
        field, why, fix = join_path(path, "height"), "must not be 0", "give it a height"
    else:
        field, why, fix = path, "the profile is 0 at every time step", "give it one that is not"
    raise ConfigError(
        f"{field}: {why}: the {road.kind} road stays level over the whole simulated window [0, {t_end:g}] s, "
        f"so every time-domain metric would be 0; {fix}, or use kind = \"flat\" for the H2 indices alone"
    )


def make_road(settings: Mapping[str, Any] | Road | None, path: str = "road", default: Road | None = None) -> Road:
    """A road from a settings table ``{"kind": ..., <fields>}``.

    Parameters
    ----------
    settings : mapping, Road or None
        ``None`` gives ``default``.  A mapping without ``kind`` keeps the default's kind and
        overrides its fields.
    path : str
        Where the settings came from, for error messages.
    default : Road
        The model's default road.
    """
    if isinstance(settings, Road):
        return settings
    default = default if default is not None else HalfSine()
    if settings is None:
        return default
    if not isinstance(settings, Mapping):
        raise ConfigError(f"{path}: expected a table, got {settings!r}")
    data = dict(settings)
    kind = data.pop("kind", default.kind)
    # On the CLI the kind has its own flag: --road KIND beside --road-set NAME=VALUE.
    cls = ROADS.lookup(kind, "--road" if path.startswith("--") else join_path(path, "kind"))
    if kind == default.kind and "kind" not in settings:
        # Override the default road's fields rather than the kind's class defaults.
        data = {**default.settings(), **data}
        data.pop("kind")
    return from_mapping(cls, data, path)
