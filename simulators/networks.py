"""Strut networks of springs, dampers and inerters.

A network is a small expression tree::

    series(parallel(damper(c), spring(k1)), parallel(inerter(b), spring(k2)))

Leaves are :class:`Spring` (admittance ``k/s``), :class:`Damper` (``c``) and
:class:`Inerter` (``b s``); :class:`Series` and :class:`Parallel` compose any number of
children to any depth.  Every network yields

* its admittance ``Q(s)`` (force / relative velocity) as a :class:`Rational`,
* a positive-real (passivity) check,
* a realisation into a :class:`~simulators.mechanics.ModelBuilder` with an internal
  coordinate for every node a series connection creates.

Named layouts (docs/models.md) are just networks in :data:`LAYOUTS`.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any, ClassVar, Iterator, Mapping

import numpy as np

from doeflow.errors import ConfigError
from doeflow.registry import unknown_choice
from doeflow.simulators.mechanics import ModelBuilder, Point
from doeflow.simulators.rational import Rational

__all__ = [
    "Network",
    "Spring",
    "Damper",
    "Inerter",
    "Series",
    "Parallel",
    "LAYOUTS",
    "parse_network",
    "resolve_layout",
]


class Network:
    """Base class of network expressions (immutable)."""

    def leaves(self) -> Iterator[Element]:
        raise NotImplementedError

    def parameters(self) -> tuple[str, ...]:
        """Names of the parameters the leaves use, in first-use order."""
        seen: dict[str, None] = {}
        for leaf in self.leaves():
            if isinstance(leaf.value, str):
                seen.setdefault(leaf.value)
        return tuple(seen)

    def inerters(self) -> tuple[Inerter, ...]:
        return tuple(leaf for leaf in self.leaves() if isinstance(leaf, Inerter))

    def admittance(self, values: Mapping[str, float], cancel: bool = True) -> Rational:
        """``Q(s)`` with the parameters set to ``values``.

        ``cancel=False`` keeps the common factors that series connections create (exact
        arithmetic, no root finding); the passivity check uses that form.
        """
        raise NotImplementedError

    def static_stiffness(self, values: Mapping[str, Any]) -> np.ndarray:
        """The steady force per unit deflection, ``lim s -> 0 of s Q(s)``, per design.

        Only springs carry a steady load (a damper's and an inerter's force vanish at rest):
        parallel members add, and a series chain is as stiff as ``(sum 1/k_i)^-1``, zero if
        any member is; so it is zero unless some path from end to end is springs alone.
        ``values`` maps parameter names to numbers or arrays of designs.
        """
        raise NotImplementedError

    def is_positive_real(self, values: Mapping[str, float]) -> bool:
        """Whether ``Q(s)`` is positive-real for these values (passivity)."""
        return self.admittance(values, cancel=False).is_positive_real()

    def expression(self) -> str:
        """The canonical expression; :func:`parse_network` reads it back."""
        raise NotImplementedError

    def realise(self, builder: ModelBuilder, top: Point, bottom: Point, prefix: str = "node") -> tuple[int, ...]:
        """Add the network's elements between two points.

        Returns the indices of the elements whose forces on ``top`` sum to the force the
        network transmits (used for the ``strut_force`` output).
        """
        raise NotImplementedError

    def __str__(self) -> str:
        return self.expression()


@dataclass(frozen=True)
class Element(Network):
    """A leaf: one element whose value is a parameter name or a number."""

    value: str | float
    kind: ClassVar[str] = ""

    def leaves(self) -> Iterator[Element]:
        yield self

    def _number(self, values: Mapping[str, float]) -> float:
        if isinstance(self.value, str):
            return float(values[self.value])
        return float(self.value)

    def expression(self) -> str:
        value = self.value if isinstance(self.value, str) else repr(float(self.value))
        return f"{self.kind}({value})"

    def realise(self, builder, top, bottom, prefix="node"):
        return (builder.add_element(self.kind, self.value, top, bottom),)

    def static_stiffness(self, values):
        if self.kind != "spring":
            return np.zeros(())
        return np.asarray(values[self.value] if isinstance(self.value, str) else self.value, dtype=float)


@dataclass(frozen=True)
class Spring(Element):
    kind: ClassVar[str] = "spring"

    def admittance(self, values, cancel=True):
        return Rational.make([self._number(values)], [1.0, 0.0], cancel)


@dataclass(frozen=True)
class Damper(Element):
    kind: ClassVar[str] = "damper"

    def admittance(self, values, cancel=True):
        return Rational.make([self._number(values)], [1.0], cancel)


@dataclass(frozen=True)
class Inerter(Element):
    kind: ClassVar[str] = "inerter"

    def admittance(self, values, cancel=True):
        return Rational.make([self._number(values), 0.0], [1.0], cancel)


@dataclass(frozen=True)
class _Composite(Network):
    children: tuple[Network, ...]
    kind: ClassVar[str] = ""

    def __post_init__(self) -> None:
        if not self.children:
            raise ConfigError(f"{self.kind}() needs at least one element")

    def leaves(self):
        for child in self.children:
            yield from child.leaves()

    def expression(self) -> str:
        return f"{self.kind}({', '.join(c.expression() for c in self.children)})"


@dataclass(frozen=True)
class Series(_Composite):
    """Children in series: admittances combine as ``(sum 1/Y_i)^-1``."""

    kind: ClassVar[str] = "series"

    def admittance(self, values, cancel=True):
        result = self.children[0].admittance(values, cancel)
        for child in self.children[1:]:
            result = result.series(child.admittance(values, cancel), cancel)
        return result

    def static_stiffness(self, values):
        parts = np.broadcast_arrays(*(child.static_stiffness(values) for child in self.children))
        held = np.all([part > 0 for part in parts], axis=0)
        compliance = sum(1.0 / np.where(held, part, 1.0) for part in parts)
        return np.where(held, 1.0 / compliance, 0.0)

    def realise(self, builder, top, bottom, prefix="node"):
        nodes = [top] + [builder.internal_point(prefix) for _ in self.children[:-1]] + [bottom]
        forces = [c.realise(builder, nodes[i], nodes[i + 1], prefix) for i, c in enumerate(self.children)]
        # The same force passes through every member of a series chain (massless nodes).
        return forces[0]


@dataclass(frozen=True)
class Parallel(_Composite):
    """Children in parallel: admittances add."""

    kind: ClassVar[str] = "parallel"

    def admittance(self, values, cancel=True):
        result = self.children[0].admittance(values, cancel)
        for child in self.children[1:]:
            result = result.add(child.admittance(values, cancel), cancel)
        return result

    def static_stiffness(self, values):
        return sum(np.asarray(child.static_stiffness(values), dtype=float) for child in self.children)

    def realise(self, builder, top, bottom, prefix="node"):
        forces: tuple[int, ...] = ()
        for child in self.children:
            forces += child.realise(builder, top, bottom, prefix)
        return forces


def require_static_path(network: Network, field: str) -> None:
    """Refuse a strut with no path of springs alone: it carries no steady load whatever its values.

    The body on such a strut has no equilibrium to start from, and its deflection under a
    random road is unbounded.
    """
    if not network.static_stiffness({n: 1.0 for n in network.parameters()}) > 0:
        raise ConfigError(
            f"{field}: the strut {network.expression()} carries no steady load (a damper's and an inerter's force "
            "vanish at rest, so the load needs a path of springs alone from body to wheel); the body would have no "
            "equilibrium. Put a spring in parallel, e.g. parallel(spring(k), ...)")


def require_static_stiffness(network: Network, values: Mapping[str, np.ndarray], path: str) -> None:
    """Refuse designs (arrays of one length) whose springs leave the strut no static stiffness."""
    stiffness = np.broadcast_to(network.static_stiffness(values), next(iter(values.values())).shape)
    if (stiffness > 0).all():
        return
    i = int(np.argmin(stiffness > 0))
    springs = dict.fromkeys(leaf.value for leaf in network.leaves() if leaf.kind == "spring")
    zero = ", ".join(f"{n} = 0" for n in springs if isinstance(n, str) and values[n][i] == 0)
    where = "" if stiffness.size == 1 else f" (row {i})"
    raise ConfigError(f"{path}: with {zero} the strut {network.expression()} carries no steady load, so the body "
                      f"has no equilibrium{where}; the load needs a path of springs of non-zero stiffness from body "
                      "to wheel")


_LEAVES = {"spring": Spring, "damper": Damper, "inerter": Inerter}
_COMPOSITES = {"series": Series, "parallel": Parallel}

#: The layouts of docs/models.md.
LAYOUTS: dict[str, Network] = {
    "base": Parallel((Spring("k"), Damper("c"))),
    "parallel": Parallel((Spring("k"), Damper("c"), Inerter("b"))),
    "series": Series((Parallel((Damper("c"), Spring("k1"))), Parallel((Inerter("b"), Spring("k2"))))),
}

_TOKEN = re.compile(
    r"\s*(?:(?P<number>[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)"
    r"|(?P<name>[A-Za-z_][A-Za-z_0-9]*)|(?P<punct>[(),])|(?P<bad>\S))"
)


def _tokens(text: str):
    pos = 0
    out = []
    while pos < len(text):
        m = _TOKEN.match(text, pos)
        if m is None or m.end() == pos:  # only trailing whitespace is left
            break
        kind = m.lastgroup
        out.append((kind, m.group(kind), m.start(kind)))
        pos = m.end()
    return out


def parse_network(text: str, field: str = "layout") -> Network:
    """Parse a network expression such as ``parallel(spring(k), damper(c))``.

    Raises
    ------
    ConfigError
        Naming ``field``, the position and what was expected.
    """
    tokens = _tokens(text)
    position = 0

    def fail(message: str, at: int | None = None) -> ConfigError:
        where = at if at is not None else (tokens[position][2] if position < len(tokens) else len(text))
        return ConfigError(f"{field}: {message} at character {where + 1} of {text!r}")

    def expect(kind: str, value: str | None = None):
        nonlocal position
        if position >= len(tokens):
            raise fail(f"expected {value or kind}, found the end")
        tok = tokens[position]
        if tok[0] != kind or (value is not None and tok[1] != value):
            raise fail(f"expected {value or kind}, found {tok[1]!r}")
        position += 1
        return tok

    def network() -> Network:
        nonlocal position
        kind, name, at = expect("name")
        if name not in _LEAVES and name not in _COMPOSITES:
            valid = ", ".join(list(_LEAVES) + list(_COMPOSITES))
            raise fail(f"unknown element {name!r} (valid: {valid})", at)
        expect("punct", "(")
        if name in _LEAVES:
            if position >= len(tokens):
                raise fail("expected a parameter name or a number")
            tkind, tvalue, tat = tokens[position]
            if tkind == "name":
                value: str | float = tvalue
            elif tkind == "number":
                value = float(tvalue)
            else:
                raise fail(f"{name}() takes a parameter name or a number", tat)
            position += 1
            expect("punct", ")")
            return _LEAVES[name](value)
        children = [network()]
        while position < len(tokens) and tokens[position][1] == ",":
            position += 1
            children.append(network())
        expect("punct", ")")
        return _COMPOSITES[name](tuple(children))

    if not tokens:
        raise ConfigError(f"{field}: empty network expression")
    result = network()
    if position != len(tokens):
        raise fail(f"unexpected {tokens[position][1]!r}")
    return result


def resolve_layout(layout: str | Network, field: str = "layout") -> Network:
    """A named layout (``base``, ``parallel``, ``series``) or a network expression."""
    if isinstance(layout, Network):
        return layout
    if not isinstance(layout, str):
        raise ConfigError(f"{field}: expected a layout name or a network expression, got {layout!r}")
    text = layout.strip()
    if text in LAYOUTS:
        return LAYOUTS[text]
    if "(" in text:
        return parse_network(text, field)
    raise unknown_choice(
        field, layout, list(LAYOUTS) + ["or an expression such as 'parallel(spring(k), damper(c))'"]
    )


def layout_name(network: Network) -> str:
    """The layout's name if it is one of :data:`LAYOUTS`, else its expression."""
    for name, known in LAYOUTS.items():
        if known == network:
            return name
    return network.expression()
