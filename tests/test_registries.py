"""The contract every registry entry keeps, built from keyword arguments as a TOML table gives
them: it fits a closed loop, the loop's vector field jits, vmaps over two variants, has a finite
gradient with respect to one of the component's numeric leaves, and does not retrace when the
leaf values change."""

# ruff: noqa: E501

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from robust_adp import ClosedLoop
from robust_adp.app.config import REGISTRIES, build_component, load_config
from robust_adp.learning import AbstractBasis, AbstractCovariancePolicy
from robust_adp.observers import AbstractObserverGain

from .conftest import CONFIGS

EYE2 = [[1.0, 0.0], [0.0, 1.0]]

# (family field of ClosedLoop, kind) -> (base config, the table put at that field).
# Nested families (bases, covariance policies, observer gains) sit in their parent's table.
EXAMPLES = {
    ("plant", "two_link_arm"): ("arm_rise", {"kind": "two_link_arm", "zeta": [5.0, 1.0, 1.0, 1.2, 9.81], "viscous_friction": [0.1, 0.2]}),
    ("plant", "surface_vessel"): ("vessel_ndo", {"kind": "surface_vessel", "inertia": [[20.0, 0.0, 0.0], [0.0, 19.0, 0.72], [0.0, 0.72, 2.7]], "damping": [[0.72, 1.3, 5.8], [0.86, 36.0, 3.0], [-0.1, -2.0, 2.0], [-0.1, -5.0, 3.0], [6.0, 4.0, 4.0]]}),
    ("plant", "euler_lagrange"): ("arm_rise", {"kind": "euler_lagrange", "dimension": 2, "M": "tests._user_plants:arm_mass_matrix", "G": "tests._user_plants:arm_gravity", "parameters": {"zeta": [5.0, 1.0, 1.0, 1.2, 9.81]}}),
    ("reference", "function"): ("arm_pd", {"kind": "function", "function": "tests._user_plants:circle_reference", "parameters": {"a": 3.0}}),
    ("reference", "linear_exosystem"): ("arm_rise", {"kind": "linear_exosystem", "generator": [[0.0, 2.0], [-2.0, 0.0]], "offset": [0.1, 0.0], "initial": [0.0, 1.0]}),
    ("disturbance", "sinusoidal"): ("arm_rise", {"kind": "sinusoidal", "amplitude": [5.0, 3.0], "frequency": [1.0, 2.0], "phase": [0.0, 0.5]}),
    ("disturbance", "vessel"): ("vessel_ndo", {"kind": "vessel", "amplitude": [12.0, 2.0, 0.7], "frequency": [1.0, 1.0, 1.0], "phase": [1.2, 0.5, 1.57], "velocity_gain": 1.5}),
    ("disturbance", "zero"): ("arm_rise", {"kind": "zero"}),
    ("error_system", "sliding_variable"): ("arm_rise", {"kind": "sliding_variable", "a1": [[15.6, 1.0], [1.0, 10.4]]}),
    ("error_system", "kinematic"): ("vessel_ndo", {"kind": "kinematic", "b_eta": 0.7}),
    ("controller", "rise"): ("arm_rise", {"kind": "rise", "ks": [210.0, 200.0], "alpha": [9.3, 149.0], "beta": 5.0, "sign_width": 0.05}),
    ("controller", "tv_rise"): ("arm_rise", {"kind": "tv_rise", "ks0": [200.0, 200.0], "gamma1": 0.96, "delta1": 0.05, "alpha0": [5.0, 80.0], "gamma2": 1.6, "delta2": 2.81, "beta": [5.0, 4.0], "sign_width": 0.05}),
    ("controller", "none"): ("arm_rise", {"kind": "none"}),
    ("controller", "pd"): ("arm_rise", {"kind": "pd", "kp": [1500.0, 1000.0], "kd": [150.0, 60.0]}),
    ("controller", "pid"): ("arm_rise", {"kind": "pid", "kp": [1500.0, 1000.0], "ki": [100.0, 50.0], "kd": [150.0, 60.0]}),
    ("controller", "computed_torque"): ("arm_rise", {"kind": "computed_torque", "kp": [900.0, 400.0], "kd": [60.0, 40.0]}),
    ("controller", "lqr"): ("arm_rise", {"kind": "lqr", "Q": [[100.0, 0.0, 0.0, 0.0], [0.0, 50.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]], "R": [[0.1, 0.0], [0.0, 0.2]], "x_eq": [0.5, 0.2, 0.0, 0.0], "u_eq": [24.0, 9.5]}),
    ("learner", "actor_critic"): ("arm_rise", None),  # the base config's learner
    ("learner", "none"): ("arm_rise", {"kind": "none"}),
    ("observer", "none"): ("vessel_ndo", {"kind": "none"}),
    ("observer", "ndo"): ("vessel_ndo", {"kind": "ndo", "initial_estimate": [1.0, 0.0, 0.0], "gain": {"kind": "linear", "scale": 100.0, "matrix": [[100.0, 0.0, 0.0], [0.0, 57.0, 2.0], [0.0, 1.4, 5.4]]}}),
    ("probing", "none"): ("arm_rise", {"kind": "none"}),
    ("probing", "function"): ("arm_rise", {"kind": "function", "function": "tests._user_plants:squared_sine_probing", "t_off": 5.0, "parameters": {"a": 2.0}}),
    ("probing", "thesis_arm"): ("arm_rise", {"kind": "thesis_arm", "amplitude": 10.0, "t_off": 5.0}),
    ("probing", "sinusoids"): ("arm_rise", {"kind": "sinusoids", "amplitude": [[1.0, 2.0], [0.5, 0.1]], "frequency": [[3.0, 7.0], [5.0, 11.0]], "t_off": 5.0}),
}  # fmt: skip


def _learner(basis, size: int, policy="none"):
    return {
        "kind": "actor_critic",
        "basis": basis,
        "Q": EYE2,
        "Q_on": ["s"],
        "R": EYE2,
        "kc": 10.0,
        "normaliser": 1.0,
        "ka1": 0.1,
        "ka2": 1.0,
        "actor_factor": 1.0,
        "cost_weight": 0.5,
        "critic_weights0": [0.3] * size,
        "actor_weights0": [0.2] * size,
        "covariance0": [10.0] * size,
        "covariance_policy": policy,
    }


NESTED = {
    (AbstractBasis, "thesis_arm"): ("arm_rise", "learner", _learner("thesis_arm", 8)),
    (AbstractBasis, "quadratic"): ("arm_rise", "learner", _learner({"kind": "quadratic", "dim": 4}, 10)),
    (AbstractBasis, "polynomial"): ("arm_rise", "learner", _learner({"kind": "polynomial", "variables": [0, 1, 2, 3], "degree": 2}, 10)),
    (AbstractBasis, "function"): ("arm_rise", "learner", _learner({"kind": "function", "function": "tests._user_plants:cubic_terms", "num_terms": 3}, 3)),
    (AbstractBasis, "thesis_vessel"): ("vessel_ndo", "learner", None),
    (AbstractCovariancePolicy, "none"): ("arm_rise", "learner", _learner("thesis_arm", 8)),
    (AbstractCovariancePolicy, "reset"): ("arm_rise", "learner", _learner("thesis_arm", 8, {"kind": "reset", "phi0": 10.0, "phi1": 5.0})),
    (AbstractObserverGain, "linear"): ("vessel_ndo", "observer", None),
}  # fmt: skip

_FAMILY_OF_FIELD = {
    "plant": "AbstractPlant",
    "reference": "AbstractReference",
    "disturbance": "AbstractDisturbance",
    "error_system": "AbstractErrorSystem",
    "controller": "AbstractRobustController",
    "learner": "AbstractLearner",
    "observer": "AbstractObserver",
    "probing": "AbstractProbingSignal",
}


def _cases():
    cases = []
    for (field, kind), (base, table) in EXAMPLES.items():
        cases.append(pytest.param(base, field, table, id=f"{field}-{kind}"))
    for (family, kind), (base, field, table) in NESTED.items():
        cases.append(pytest.param(base, field, table, id=f"{family.__name__}-{kind}"))
    return cases


def test_every_registry_entry_has_an_example():
    listed = {(_FAMILY_OF_FIELD[field], kind) for field, kind in EXAMPLES}
    listed |= {(family.__name__, kind) for family, kind in NESTED}
    entries = {(base.__name__, kind) for base, registry in REGISTRIES.items() for kind in registry}
    assert listed == entries


def _loop_with(base: str, field: str, table: dict | None) -> ClosedLoop:
    """The base config's loop with `table` built into `field` (None: the base's own)."""
    loop = load_config(CONFIGS / f"{base}.toml").loop
    if table is None:
        return loop
    registry = next(r for b, r in REGISTRIES.items() if b.__name__ == _FAMILY_OF_FIELD[field])
    component = build_component(registry, table, field)
    fields = {name: getattr(loop, name) for name in _FAMILY_OF_FIELD}
    fields |= {"initial": loop.initial, "model": loop.model, field: component}
    if field == "plant":
        fields["model"] = component
    return ClosedLoop(**fields)


def _numeric_leaf_path(loop: ClosedLoop, field: str):
    """A selector for the component's first inexact array leaf (the plant's initial state
    where the component has none)."""
    leaves = jax.tree.leaves(getattr(loop, field))
    inexact = [i for i, x in enumerate(leaves) if eqx.is_inexact_array(x)]
    if not inexact:
        return lambda l: l.initial
    return lambda l: jax.tree.leaves(getattr(l, field))[inexact[0]]


@pytest.mark.parametrize("base, field, table", _cases())
def test_registry_entry_contract(base, field, table):
    loop = _loop_with(base, field, table)
    select = _numeric_leaf_path(loop, field)
    t = jnp.asarray(0.3)
    traces = []

    @eqx.filter_jit
    def rate(loop_):
        traces.append(None)
        y0 = loop_.init()
        return jax.tree.leaves(loop_.vector_field(t, y0))

    first = rate(loop)
    assert all(np.all(np.isfinite(x)) for x in first)
    leaf = select(loop)
    shifted = eqx.tree_at(select, loop, jax.tree.map(lambda x: x * 1.01 + 0.001, leaf))
    rate(shifted)
    assert len(traces) == 1, "new leaf values retraced"

    # vmap over two variants: the batched field is the field of each variant.
    pair = jax.tree.map(
        lambda a, b: jnp.stack([a, b]) if eqx.is_array(a) else a,
        eqx.filter(loop, eqx.is_array),
        eqx.filter(shifted, eqx.is_array),
    )
    static = eqx.filter(loop, eqx.is_array, inverse=True)

    def field_of(dynamic):
        loop_ = eqx.combine(dynamic, static)
        return jax.tree.leaves(loop_.vector_field(t, loop_.init()))

    batched = jax.vmap(field_of)(pair)
    for b, a, s in zip(batched, first, rate(shifted), strict=True):
        np.testing.assert_allclose(b[0], a, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(b[1], s, rtol=1e-12, atol=1e-12)

    def scalar(value):
        loop_ = eqx.tree_at(select, loop, value)
        derivative = loop_.vector_field(t, loop_.init())
        return sum(jnp.sum(jnp.tanh(x)) for x in jax.tree.leaves(derivative))

    gradient = jax.grad(scalar)(leaf)
    assert jax.tree.all(jax.tree.map(lambda g: bool(jnp.all(jnp.isfinite(g))), gradient))
