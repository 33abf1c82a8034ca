"""Strut-network algebra, passivity and realisation.

Oracles: admittances derived by hand from the element laws (docs/models.md) and
the source's Eq. 3-9, evaluated independently of the state-space realisation.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from doeflow.errors import ConfigError
from doeflow.simulators import QuarterCar
from doeflow.simulators.networks import (
    LAYOUTS,
    Damper,
    Inerter,
    Parallel,
    Series,
    Spring,
    parse_network,
    resolve_layout,
)

VALUES = {"k": 24000.0, "c": 1200.0, "b": 20.0, "k1": 48000.0, "k2": 36000.0, "b2": 7.0, "c2": 800.0}
FREQS = np.linspace(0.05, 30.0, 400)
S = 2j * np.pi * FREQS


def eq_3_9(Q, ms=63.0, mu=12.0, kt=70000.0, s=S):
    """Road -> sprung-mass displacement, Eq. 3-9 of the source."""
    return kt * Q / (ms * s * (mu * s**2 + kt) + ((mu + ms) * s**2 + kt) * Q)


#: The named layouts' admittances, written by hand: ``(values, s) -> Q(s)``.
LAYOUT_ADMITTANCES = {
    "base": lambda v, s: v["k"] / s + v["c"],
    "parallel": lambda v, s: v["k"] / s + v["c"] + v["b"] * s,
    "series": lambda v, s: 1.0 / (1.0 / (v["c"] + v["k1"] / s) + 1.0 / (v["b"] * s + v["k2"] / s)),
}


def test_named_layouts_match_reference_admittances():
    for name, formula in LAYOUT_ADMITTANCES.items():
        got = LAYOUTS[name].admittance(VALUES)(S)
        np.testing.assert_allclose(got, formula(VALUES, S), rtol=1e-10)


def test_series_and_parallel_algebra():
    k, c = 5000.0, 300.0
    # Two springs in series: k1 k2 / (k1 + k2) / s; in parallel: (k1 + k2) / s.
    ser = Series((Spring("a"), Spring("b"))).admittance({"a": k, "b": 2 * k})
    par = Parallel((Spring("a"), Spring("b"))).admittance({"a": k, "b": 2 * k})
    np.testing.assert_allclose(ser(S), (k * 2 * k / (3 * k)) / S, rtol=1e-12)
    np.testing.assert_allclose(par(S), 3 * k / S, rtol=1e-12)
    # A Maxwell element (spring in series with a damper): k c / (k + c s).
    maxwell = Series((Spring("k"), Damper("c"))).admittance({"k": k, "c": c})
    np.testing.assert_allclose(maxwell(S), k * c / (k + c * S), rtol=1e-12)
    assert maxwell.relative_degree == 1
    # Parallel of an element with itself cancels the common factor of s.
    assert Parallel((Spring("k"), Spring("k"))).admittance({"k": k}).den.size == 2


def test_zero_element_in_series_opens_the_branch():
    net = Parallel((Spring("k"), Series((Inerter("b"), Spring("k2")))))
    Q = net.admittance({"k": 1000.0, "b": 0.0, "k2": 5000.0})
    np.testing.assert_allclose(Q(S), 1000.0 / S, rtol=1e-12)


USER_NETWORKS = {
    # Spring in parallel with a damper and a tuned inerter-spring branch.
    "parallel(spring(k), damper(c), series(inerter(b), spring(k2)))":
        lambda v, s: v["k"] / s + v["c"] + 1.0 / (1.0 / (v["b"] * s) + s / v["k2"]),
    # Two inerters and a chain of two internal nodes, beside the spring that holds the body up.
    "parallel(spring(k), series(parallel(inerter(b), damper(c)), parallel(inerter(b2), spring(k1)), spring(k2)))":
        lambda v, s: v["k"] / s + 1.0 / (1.0 / (v["b"] * s + v["c"]) + 1.0 / (v["b2"] * s + v["k1"] / s) + s / v["k2"]),
    # Spring in parallel with a damper-inerter series pair (a massless internal node).
    "parallel(spring(k), series(damper(c), inerter(b)))":
        lambda v, s: v["k"] / s + 1.0 / (1.0 / v["c"] + 1.0 / (v["b"] * s)),
    # Three levels deep.
    "series(spring(k1), parallel(damper(c2), series(inerter(b), spring(k2)), spring(k)))":
        lambda v, s: 1.0 / (s / v["k1"] + 1.0 / (v["c2"] + 1.0 / (1.0 / (v["b"] * s) + s / v["k2"]) + v["k"] / s)),
}


@pytest.mark.parametrize("expression", list(USER_NETWORKS))
def test_user_network_admittance_and_state_space_response(expression):
    network = parse_network(expression)
    hand = USER_NETWORKS[expression](VALUES, S)
    np.testing.assert_allclose(network.admittance(VALUES)(S), hand, rtol=1e-9)
    assert network.is_positive_real(VALUES)
    # The state-space model built from the node realisation has the frequency response
    # Eq. 3-9 gives for this Q(s).
    car = QuarterCar(layout=expression)
    params = {n: VALUES[n] for n in network.parameters()}
    H = car.frequency_response(params, FREQS, ["zs"])["zs"][:, 0]
    np.testing.assert_allclose(H, eq_3_9(hand), rtol=1e-8, atol=1e-12)


def test_two_inerter_chain_has_internal_states():
    expression = "parallel(spring(k), series(parallel(inerter(b), damper(c)), parallel(inerter(b2), spring(k1)), spring(k2)))"
    car = QuarterCar(layout=expression)
    A, *_ = car.state_space({n: VALUES[n] for n in parse_network(expression).parameters()})
    # zs, zu and two internal nodes; the node between inerters is inertial (2 states), the
    # node before the last spring is inertial through b2 as well: 2 * 4 = 8 states.
    assert A.shape == (8, 8)
    assert [c for c in car.mechanical_model.coordinates if c.startswith("node")] == ["node1", "node2"]


def _networks(depth=3):
    leaf = st.sampled_from([Spring, Damper, Inerter]).flatmap(
        lambda cls: st.sampled_from(["p0", "p1", "p2", "p3", "p4"]).map(cls)
    )
    return st.recursive(
        leaf,
        lambda children: st.tuples(st.sampled_from([Series, Parallel]), st.lists(children, min_size=2, max_size=3)).map(
            lambda t: t[0](tuple(t[1]))
        ),
        max_leaves=6,
    )


@settings(max_examples=60, deadline=None)
@given(_networks(), st.lists(st.floats(0.5, 5e4), min_size=5, max_size=5))
def test_every_passive_network_is_positive_real(network, values):
    params = {f"p{i}": v for i, v in enumerate(values)}
    assert network.is_positive_real(params)
    # Its expression parses back to the same network.
    assert parse_network(network.expression()) == network


@pytest.mark.parametrize(
    "expression, negative",
    [
        ("parallel(spring(k), damper(c))", "c"),
        ("parallel(spring(k), damper(c))", "k"),
        ("parallel(spring(k), damper(c), inerter(b))", "b"),
        ("series(spring(k), damper(c))", "c"),
        ("series(parallel(damper(c), spring(k1)), parallel(inerter(b), spring(k2)))", "k2"),
    ],
)
def test_a_negative_element_is_not_positive_real(expression, negative):
    values = dict(VALUES)
    values[negative] = -values[negative]
    assert not parse_network(expression).is_positive_real(values)
    assert parse_network(expression).is_positive_real(VALUES)


@pytest.mark.parametrize(
    "text, fragment",
    [
        ("", "empty"),
        ("parallel(spring(k), damper(c)", "expected"),
        ("parallel(spring(k) damper(c))", "expected"),
        ("magnet(k)", "unknown element 'magnet'"),
        ("spring(k, c)", "expected"),
        ("spring()", "parameter name or a number"),
        ("parallel(spring(k)) extra", "unexpected"),
        ("parallel(spring(k), damper($))", "parameter name or a number"),
    ],
)
def test_parse_errors_name_the_problem(text, fragment):
    with pytest.raises(ConfigError) as info:
        parse_network(text, "--layout")
    assert "--layout" in str(info.value)
    assert fragment in str(info.value)


def test_resolve_layout_unknown_name_lists_the_layouts():
    with pytest.raises(ConfigError) as info:
        resolve_layout("paralel", "simulator.layout")
    message = str(info.value)
    assert "simulator.layout" in message and "parallel" in message and "series" in message


def test_numeric_leaves_and_leaf_parameters_join_the_model():
    car = QuarterCar(layout="parallel(spring(k), damper(c2), inerter(3.5))")
    assert "c2" in car.parameters and car.parameters["c2"].default is None
    Q = car.network.admittance({"k": 1000.0, "c2": 10.0})
    np.testing.assert_allclose(Q(S), 1000.0 / S + 10.0 + 3.5 * S, rtol=1e-12)
    with pytest.raises(ConfigError, match="c2"):
        car.simulate({})  # c2 has no default
    with pytest.raises(ConfigError, match="unknown parameter"):
        car.simulate({"c2": 100.0, "c3": 1.0})


def test_the_coordinate_split_is_checked_on_every_design_of_a_group():
    # Two designs whose zero patterns agree but whose matrices do not: the second has mass
    # on the coordinate the first treats as massless.  The first design's split must not be
    # applied to it.
    from doeflow.simulators.mechanics import coordinate_split, split_holds

    M = np.array([np.diag([2.0, 0.0]), np.diag([2.0, 0.5])])
    C = np.array([[[1.0, -1.0], [-1.0, 1.0]]] * 2)
    K = np.array([np.diag([1.0, 3.0])] * 2)
    split = coordinate_split(M[0], C[0], K[0])
    assert [t.shape[1] for t in split] == [1, 1, 0, 0]
    np.testing.assert_array_equal(split_holds(split, M, C, K), [True, False])
    own = coordinate_split(M[1], C[1], K[1])
    assert [t.shape[1] for t in own] == [2, 0, 0, 0] and split_holds(own, M[1:], C[1:], K[1:]).all()


@pytest.mark.parametrize("model, layout", [
    ("quarter-car", "base"), ("quarter-car", "parallel"), ("quarter-car", "series"),
    ("quarter-car", "parallel(spring(k), series(damper(c), inerter(b)))"),
    ("half-car", "base"), ("half-car", "parallel"),
])
def test_a_layout_reads_exactly_its_used_parameters(model, layout):
    # The oracle is the simulation itself: a parameter changes some metric if and only if
    # the layout's model reads it.
    from doeflow.simulators import HalfCar

    car = (QuarterCar if model == "quarter-car" else HalfCar)(layout=layout, t_end=2.0, dt=0.002)
    defaults = car.defaults()
    before = car.simulate(defaults).metrics
    changes = set()
    for name, value in defaults.items():
        after = car.simulate({**defaults, name: 1.3 * value}).metrics
        if any(abs(after[m] - before[m]) > 1e-9 * max(abs(before[m]), 1e-300) for m in before):
            changes.add(name)
    assert set(car.used_parameters) == changes
    assert list(car.used_parameters) == [n for n in car.parameters if n in changes]  # in parameters order


@pytest.mark.parametrize("expression", list(USER_NETWORKS) + list(LAYOUT_ADMITTANCES))
def test_static_stiffness_is_the_admittance_limit(expression):
    # The oracle: s Q(s) as s -> 0, from the hand-derived admittances above.
    network = resolve_layout(expression, "layout")
    formula = {**USER_NETWORKS, **LAYOUT_ADMITTANCES}[expression]
    s = 1e-7
    assert network.static_stiffness(VALUES) == pytest.approx((s * formula(VALUES, s)).real, rel=1e-5)
    # One value per design; a spring at zero may leave no path of springs alone.
    springs = [leaf.value for leaf in network.leaves() if leaf.kind == "spring"]
    columns = {n: np.array([v, v, 2 * v]) for n, v in VALUES.items()}
    columns[springs[0]] = np.array([1.0, 0.0, 2.0]) * VALUES[springs[0]]
    stiffness = network.static_stiffness(columns)
    doubled = {n: 2 * v for n, v in VALUES.items()}
    assert stiffness[0] == pytest.approx(network.static_stiffness(VALUES), rel=1e-12)
    assert stiffness[2] == pytest.approx(network.static_stiffness(doubled), rel=1e-12)
    assert stiffness[1] == pytest.approx(network.static_stiffness({**VALUES, springs[0]: 0.0}), rel=1e-12)


@pytest.mark.parametrize("layout, given, fragment", [
    ("series(parallel(damper(c), spring(k1)), inerter(b))", {}, "layout: the strut series("),
    ("parallel(damper(c), inerter(b))", {}, "carries no steady load"),
    ("parallel", {"k": 0.0}, "params: with k = 0 the strut parallel(spring(k), damper(c), inerter(b))"),
    ("series", {"k2": 0.0}, "params: with k2 = 0 the strut series("),
])
def test_a_strut_that_holds_no_steady_load_is_refused(layout, given, fragment):
    with pytest.raises(ConfigError) as info:
        QuarterCar(layout=layout).simulate(given)
    assert fragment in str(info.value)

