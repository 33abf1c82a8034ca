"""Linear mechanical systems: assembly into M, C, K and reduction to state space.

A :class:`MechanicalModel` is a set of generalised coordinates (body heave, roll, wheel
hops, internal strut nodes), inertias on some of them, two-terminal elements (spring,
damper, inerter) between *points*, tyre springs to road inputs, and named outputs.

A point is a linear functional of the coordinates, so a strut can attach to the body
point ``z2 - a phi`` of a half-car as easily as to a wheel.  Element values and point
coefficients name parameters; everything is evaluated for a whole table of designs at once
(arrays of shape ``(n_designs, ...)``).

Reduction (:func:`reduce_to_state_space`) is one general method for every network: the
coordinates are split into an inertial part (range of M), a damped massless part and a
purely elastic massless part (condensed statically); the remaining null space of
``M + C + K`` is disconnected and dropped.  This covers internal strut nodes with or
without inertance (a series inerter makes a node inertial) and elements set to zero.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np

from doeflow.errors import SimulationError

__all__ = [
    "Term",
    "ElementSpec",
    "OutputTerm",
    "OutputSpec",
    "MechanicalModel",
    "ModelBuilder",
    "StateSpaceBatch",
    "assemble",
    "reduce_to_state_space",
]

ELEMENT_KINDS = ("spring", "damper", "inerter")


@dataclass(frozen=True)
class Term:
    """``scale * value(param) * x[coordinate]``: one term of a linear functional."""

    coordinate: int
    scale: float = 1.0
    param: str | None = None


Point = tuple[Term, ...]


def negate(point: Point) -> Point:
    return tuple(Term(t.coordinate, -t.scale, t.param) for t in point)


def difference(a: Point, b: Point) -> Point:
    """The functional ``a - b``."""
    return tuple(a) + negate(b)


@dataclass(frozen=True)
class ElementSpec:
    """A two-terminal element between two points; ``value`` is a parameter name or a number.

    Its force on the ``top`` point is ``Y (bottom - top)``: ``k dx``, ``c dv`` or ``b da``
    (Eq. 3-3, 3-4 and 5-7 of the source).
    """

    kind: str
    value: str | float
    top: Point
    bottom: Point


@dataclass(frozen=True)
class TyreSpec:
    """A spring between a coordinate and a road input (``F = k (u - x)``)."""

    coordinate: int
    stiffness: str | float
    input: int


@dataclass(frozen=True)
class OutputTerm:
    """One term of an output: ``scale * value(param) * quantity``.

    ``quantity`` is ``"x"``, ``"v"`` or ``"a"`` of a point (displacement, velocity,
    acceleration), or ``"u"`` of a road input.
    """

    quantity: str
    point: Point = ()
    input: int | None = None
    scale: float = 1.0
    param: str | float | None = None


@dataclass(frozen=True)
class OutputSpec:
    name: str
    terms: tuple[OutputTerm, ...]
    unit: str = ""


@dataclass(frozen=True)
class MechanicalModel:
    """An assembled description; evaluate with :func:`assemble` for a table of designs."""

    coordinates: tuple[str, ...]
    masses: tuple[tuple[int, str | float], ...]
    elements: tuple[ElementSpec, ...]
    tyres: tuple[TyreSpec, ...]
    inputs: tuple[str, ...]
    outputs: tuple[OutputSpec, ...]

    @property
    def n_coordinates(self) -> int:
        return len(self.coordinates)

    @property
    def output_names(self) -> tuple[str, ...]:
        return tuple(o.name for o in self.outputs)

    def parameter_names(self) -> set[str]:
        """Every parameter the model reads: masses, element values, tyres, point and output scales."""
        values: list[Any] = [mass for _, mass in self.masses]
        values += [e.value for e in self.elements] + [t.stiffness for t in self.tyres]
        values += [t.param for e in self.elements for t in e.top + e.bottom]
        for output in self.outputs:
            values += [term.param for term in output.terms]
            values += [t.param for term in output.terms for t in term.point]
        return {v for v in values if isinstance(v, str)}

    def point_parameters(self) -> set[str]:
        """Parameters that scale point coefficients (e.g. the half track ``a``)."""
        names = set()
        for e in self.elements:
            for t in e.top + e.bottom:
                if t.param is not None:
                    names.add(t.param)
        return names


@dataclass
class ModelBuilder:
    """Mutable helper that collects coordinates, elements and outputs."""

    coordinates: list[str] = field(default_factory=list)
    masses: list[tuple[int, str | float]] = field(default_factory=list)
    elements: list[ElementSpec] = field(default_factory=list)
    tyres: list[TyreSpec] = field(default_factory=list)
    inputs: list[str] = field(default_factory=list)
    outputs: list[OutputSpec] = field(default_factory=list)

    def add_coordinate(self, name: str, mass: str | float | None = None) -> Point:
        """Add a generalised coordinate (with an optional inertia); return its point."""
        if name in self.coordinates:
            raise ValueError(f"coordinate {name!r} exists")
        self.coordinates.append(name)
        index = len(self.coordinates) - 1
        if mass is not None:
            self.masses.append((index, mass))
        return (Term(index),)

    def internal_point(self, prefix: str = "node") -> Point:
        """A new massless coordinate for an internal node of a strut network."""
        i = sum(1 for c in self.coordinates if c.startswith(prefix))
        return self.add_coordinate(f"{prefix}{i + 1}")

    def add_element(self, kind: str, value: str | float, top: Point, bottom: Point) -> int:
        if kind not in ELEMENT_KINDS:
            raise ValueError(f"unknown element kind {kind!r}")
        self.elements.append(ElementSpec(kind, value, tuple(top), tuple(bottom)))
        return len(self.elements) - 1

    def add_input(self, name: str) -> int:
        self.inputs.append(name)
        return len(self.inputs) - 1

    def add_tyre(self, point: Point, stiffness: str | float, input_index: int) -> None:
        if len(point) != 1 or point[0].scale != 1.0 or point[0].param is not None:
            raise ValueError("a tyre attaches to a single coordinate")
        self.tyres.append(TyreSpec(point[0].coordinate, stiffness, input_index))

    def add_output(self, name: str, *terms: OutputTerm, unit: str = "") -> None:
        self.outputs.append(OutputSpec(name, tuple(terms), unit))

    def element_force_terms(self, indices: Sequence[int], scale: float = 1.0) -> tuple[OutputTerm, ...]:
        """Output terms for the summed force on the top point of the given elements."""
        quantity = {"spring": "x", "damper": "v", "inerter": "a"}
        terms = []
        for i in indices:
            e = self.elements[i]
            terms.append(
                OutputTerm(quantity[e.kind], difference(e.bottom, e.top), scale=scale, param=e.value)
            )
        return tuple(terms)

    def build(self) -> MechanicalModel:
        return MechanicalModel(
            coordinates=tuple(self.coordinates),
            masses=tuple(self.masses),
            elements=tuple(self.elements),
            tyres=tuple(self.tyres),
            inputs=tuple(self.inputs),
            outputs=tuple(self.outputs),
        )


# --------------------------------------------------------------------------- evaluation


def _value(spec: str | float | None, params: Mapping[str, np.ndarray], n_designs: int) -> np.ndarray:
    if spec is None:
        return np.ones(n_designs)
    if isinstance(spec, str):
        return np.broadcast_to(np.asarray(params[spec], dtype=float), (n_designs,))
    return np.full(n_designs, float(spec))


def _functional(point: Point, params: Mapping[str, np.ndarray], n: int, n_designs: int) -> np.ndarray:
    """Row vectors ``(n_designs, n)`` of a point functional."""
    r = np.zeros((n_designs, n))
    for t in point:
        r[:, t.coordinate] += t.scale * _value(t.param, params, n_designs)
    return r


def assemble(model: MechanicalModel, params: Mapping[str, np.ndarray], n_designs: int):
    """Mass, damping and stiffness matrices and the road input matrix, per design.

    Returns
    -------
    M, C, K : ndarray, shape (n_designs, n, n)
    F : ndarray, shape (n_designs, n, n_inputs)
        Generalised force per unit road displacement (``kt`` at the tyre's coordinate).
    """
    n = model.n_coordinates
    M = np.zeros((n_designs, n, n))
    C = np.zeros((n_designs, n, n))
    K = np.zeros((n_designs, n, n))
    F = np.zeros((n_designs, n, len(model.inputs)))
    for index, mass in model.masses:
        M[:, index, index] += _value(mass, params, n_designs)
    target = {"spring": K, "damper": C, "inerter": M}
    for e in model.elements:
        r = _functional(difference(e.bottom, e.top), params, n, n_designs)
        target[e.kind] += _value(e.value, params, n_designs)[:, None, None] * r[:, :, None] * r[:, None, :]
    for tyre in model.tyres:
        kt = _value(tyre.stiffness, params, n_designs)
        K[:, tyre.coordinate, tyre.coordinate] += kt
        F[:, tyre.coordinate, tyre.input] += kt
    return M, C, K, F


@dataclass(frozen=True)
class StateSpaceBatch:
    """``z' = A z + B u``, ``y = C z + D u`` for a batch of designs of one structure.

    ``u`` are road displacements.  ``output_names`` label the rows of ``C``/``D``.
    """

    A: np.ndarray  # (N, ns, ns)
    B: np.ndarray  # (N, ns, m)
    C: np.ndarray  # (N, p, ns)
    D: np.ndarray  # (N, p, m)
    output_names: tuple[str, ...]
    state_names: tuple[str, ...]

    @property
    def n_designs(self) -> int:
        return self.A.shape[0]

    @property
    def n_states(self) -> int:
        return self.A.shape[1]

    def select(self, names: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
        """``C`` and ``D`` rows of the named outputs."""
        idx = [self.output_names.index(n) for n in names]
        return self.C[:, idx, :], self.D[:, idx, :]


def _split(matrix: np.ndarray, basis: np.ndarray, rtol: float = 1e-10) -> tuple[np.ndarray, np.ndarray]:
    """Split the span of ``basis`` into the range and the null space of a PSD matrix on it."""
    if basis.shape[1] == 0:
        return basis, basis
    sub = basis.T @ matrix @ basis
    w, V = np.linalg.eigh(0.5 * (sub + sub.T))
    scale = float(np.max(np.abs(w))) if w.size else 0.0
    big = w > rtol * scale if scale > 0 else np.zeros(w.size, dtype=bool)
    return basis @ V[:, big], basis @ V[:, ~big]


def _solve(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Batched ``a^-1 b`` that tolerates empty blocks."""
    if a.shape[-1] == 0 or b.shape[-1] == 0:
        return np.zeros(a.shape[:-2] + (a.shape[-1], b.shape[-1]))
    return np.linalg.solve(a, b)


def _structure_key(model: MechanicalModel, params: Mapping[str, np.ndarray], n_designs: int) -> np.ndarray:
    """Per design, which element values and point coefficients are zero.

    Null spaces of M, C and K depend only on this pattern, so designs that share it share
    one coordinate transformation and one state dimension.
    """
    columns = [_value(e.value, params, n_designs) == 0 for e in model.elements]
    columns += [_value(p, params, n_designs) == 0 for p in sorted(model.point_parameters())]
    if not columns:
        return np.zeros((n_designs, 1), dtype=bool)
    return np.stack(columns, axis=1)


def _output_rows(model: MechanicalModel, params, n_designs: int):
    """``y = Lx x + Lv v + La a + Lu u``: the four coefficient arrays of every output."""
    n, m, p = model.n_coordinates, len(model.inputs), len(model.outputs)
    L = {q: np.zeros((n_designs, p, n)) for q in "xva"}
    Lu = np.zeros((n_designs, p, m))
    for i, out in enumerate(model.outputs):
        for term in out.terms:
            coef = term.scale * _value(term.param, params, n_designs)
            if term.quantity == "u":
                Lu[:, i, term.input] += coef
            else:
                L[term.quantity][:, i, :] += coef[:, None] * _functional(term.point, params, n, n_designs)
    return L["x"], L["v"], L["a"], Lu


def reduce_to_state_space(
    model: MechanicalModel, params: Mapping[str, np.ndarray], n_designs: int
) -> list[tuple[np.ndarray, StateSpaceBatch]]:
    """State-space models of every design, grouped by structure.

    Returns
    -------
    list of (design indices, StateSpaceBatch)
        Designs whose zero pattern differs (say ``b = 0`` beside ``b > 0`` in a series
        strut) have different state dimensions and come back in separate groups.
    """
    M, C, K, F = assemble(model, params, n_designs)
    Lx, Lv, La, Lu = _output_rows(model, params, n_designs)
    keys = _structure_key(model, params, n_designs)
    _, group_of = np.unique(keys, axis=0, return_inverse=True)
    groups = []
    for g in range(int(group_of.max()) + 1):
        pending = np.flatnonzero(group_of == g)
        # The split is taken from the group's first design and checked on every other:
        # designs whose blocks do not match (a cancellation the zero pattern cannot see)
        # form a group of their own.
        while pending.size:
            split = coordinate_split(M[pending[0]], C[pending[0]], K[pending[0]])
            ok = split_holds(split, M[pending], C[pending], K[pending])
            idx = pending[ok]
            ss = _reduce_group(model, M[idx], C[idx], K[idx], F[idx], Lx[idx], Lv[idx], La[idx], Lu[idx], split)
            groups.append((idx, _without_drift(ss)))
            pending = pending[~ok]
    return groups


def _without_drift(ss: StateSpaceBatch, rtol: float = 1e-10) -> StateSpaceBatch:
    """``ss`` without the states nothing restores and nothing observes (``A z = 0``, ``C z = 0``).

    A strut node joined only through dampers and inerters (``series(damper(c), inerter(b))``)
    has no position at rest: it may sit anywhere, its position changes no force and no output,
    and it gives ``A`` a zero eigenvalue, so the static equilibrium and the H2 indices would
    be singular.  Those directions are removed by an orthogonal change of state basis, which
    leaves every output exactly as it was.  The null space is structural (it comes from which
    elements a node has), found on the first design and checked on every design of the batch.
    """
    A, C = ss.A, ss.C
    ns = A.shape[1]
    if ns == 0:
        return ss

    def normalised(X):
        return X / np.maximum(np.abs(X).reshape(len(X), -1).max(axis=1), 1e-300)[:, None, None]

    _, singular, Vt = np.linalg.svd(np.concatenate([normalised(A[:1])[0], normalised(C[:1])[0]], axis=0))
    rank = int(np.sum(singular > rtol * max(float(singular[0]), 1e-300)))
    if rank == ns:
        return ss
    keep, drift = Vt[:rank].T, Vt[rank:].T
    An, Cn = normalised(A), normalised(C)
    residual = np.maximum(np.abs(An @ drift).reshape(len(A), -1).max(axis=1),
                          np.abs(Cn @ drift).reshape(len(A), -1).max(axis=1))
    if not np.all(residual <= 1e2 * rtol):  # not the same structure on every design: leave it
        return ss
    return StateSpaceBatch(keep.T @ A @ keep, keep.T @ ss.B, C @ keep, ss.D, ss.output_names,
                           tuple(f"z{i}" for i in range(rank)))


def coordinate_split(M: np.ndarray, C: np.ndarray, K: np.ndarray):
    """``(Ta, Tb, Tc, Td)``: inertial, damped massless, elastic massless and disconnected coordinates."""
    n = M.shape[0]
    Ta, rest = _split(M, np.eye(n))
    Tb, rest = _split(C, rest)
    Tc, Td = _split(K, rest)
    return Ta, Tb, Tc, Td


def split_holds(split, M: np.ndarray, C: np.ndarray, K: np.ndarray, rtol: float = 1e-10) -> np.ndarray:
    """Per design, whether ``split`` (from :func:`coordinate_split`) is the design's own.

    Each matrix must vanish on the coordinates below its level (M outside ``Ta``, C on
    ``Tc`` and ``Td``, K on ``Td``) and be non-singular on its own block.
    """
    Ta, Tb, Tc, Td = split
    N = M.shape[0]
    ok = np.ones(N, dtype=bool)

    def block(A, T, U=None):
        U = T if U is None else U
        return np.swapaxes(T, 0, 1)[None] @ A @ U[None]

    for A, own, below in ((M, Ta, np.concatenate([Tb, Tc, Td], axis=1)), (C, Tb, np.concatenate([Tc, Td], axis=1)),
                          (K, Tc, Td)):
        scale = np.maximum(np.abs(A).reshape(N, -1).max(axis=1), 1e-300)
        if below.shape[1]:
            ok &= np.abs(block(A, below)).reshape(N, -1).max(axis=1) <= rtol * scale * 1e2
        if own.shape[1]:
            w = np.linalg.eigvalsh(0.5 * (block(A, own) + np.swapaxes(block(A, own), 1, 2)))
            ok &= w[:, 0] > rtol * np.maximum(w[:, -1], 1e-300)
    return ok


def _reduce_group(model, M, C, K, F, Lx, Lv, La, Lu, split) -> StateSpaceBatch:
    N, n, _ = M.shape
    m = F.shape[2]
    Ta, Tb, Tc, _dropped = split
    na, nb, nc = Ta.shape[1], Tb.shape[1], Tc.shape[1]
    if na == 0:
        raise SimulationError("the mechanical model has no inertia")
    T = np.concatenate([Ta, Tb, Tc], axis=1)  # (n, na+nb+nc); the dropped part is disconnected
    Mq = T.T @ M @ T
    Cq = T.T @ C @ T
    Kq = T.T @ K @ T
    Fq = T.T @ F
    ab = slice(0, na + nb)
    ic = slice(na + nb, na + nb + nc)
    ia, ib = slice(0, na), slice(na, na + nb)

    # Static condensation of the elastic massless coordinates q_c.
    Kcc = Kq[:, ic, ic]
    KccInv_Kc_ab = _solve(Kcc, Kq[:, ic, ab])
    KccInv_Fc = _solve(Kcc, Fq[:, ic, :])
    Kt = Kq[:, ab, ab] - Kq[:, ab, ic] @ KccInv_Kc_ab
    Ft = Fq[:, ab, :] - Kq[:, ab, ic] @ KccInv_Fc

    ns = 2 * na + nb
    A = np.zeros((N, ns, ns))
    B = np.zeros((N, ns, m))
    A[:, :na, na:2 * na] = np.eye(na)
    # Damped massless coordinates: first order, q_b' = Gb z + Hb u.
    Kt_aa, Kt_ab = Kt[:, ia, ia], Kt[:, ia, ib]
    Kt_ba, Kt_bb = Kt[:, ib, ia], Kt[:, ib, ib]
    Caa, Cab, Cba, Cbb = Cq[:, ia, ia], Cq[:, ia, ib], Cq[:, ib, ia], Cq[:, ib, ib]
    Gb = -_solve(Cbb, np.concatenate([Kt_ba, Cba, Kt_bb], axis=2)) if nb else np.zeros((N, 0, ns))
    Hb = _solve(Cbb, Ft[:, ib, :]) if nb else np.zeros((N, 0, m))
    Ga = -np.concatenate([Kt_aa, Caa, Kt_ab], axis=2) - Cab @ Gb
    Ha = Ft[:, ia, :] - Cab @ Hb
    Maa = Mq[:, ia, ia]
    A[:, na:2 * na, :] = np.linalg.solve(Maa, Ga)
    B[:, na:2 * na, :] = np.linalg.solve(Maa, Ha)
    if nb:
        A[:, 2 * na:, :] = Gb
        B[:, 2 * na:, :] = Hb
    if not np.all(np.isfinite(A)) or not np.all(np.isfinite(B)):
        raise SimulationError("the strut network has a node that no element determines")

    # Coordinates from states: x = P z (+ Pu u, zero when roads act on inertial coordinates).
    P = np.zeros((N, n, ns))
    P[:, :, :na] = Ta - Tc @ KccInv_Kc_ab[:, :, :na] if nc else Ta
    if nb:
        P[:, :, 2 * na:] = Tb - Tc @ KccInv_Kc_ab[:, :, na:] if nc else Tb
    Pu = Tc @ KccInv_Fc if nc else np.zeros((N, n, m))
    PB = P @ B
    scale = max(1.0, float(np.max(np.abs(B))))
    if np.max(np.abs(Pu), initial=0.0) > 1e-12 or np.max(np.abs(PB), initial=0.0) > 1e-9 * scale:
        raise SimulationError("road inputs must act on coordinates with inertia")
    PA = P @ A
    PAA = PA @ A
    Cout = Lx @ P + Lv @ PA + La @ PAA
    Dout = La @ (PA @ B) + Lu
    state_names = tuple(
        [f"q{i}" for i in range(na)] + [f"v{i}" for i in range(na)] + [f"r{i}" for i in range(nb)]
    )
    return StateSpaceBatch(A, B, Cout, Dout, tuple(o.name for o in model.outputs), state_names)
