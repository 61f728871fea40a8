"""A user's reference and basis: `FunctionReference`, `PolynomialBasis`, `FunctionBasis`."""

import itertools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import robust_adp as radp
from robust_adp import learning, references
from robust_adp.app.config import ConfigError
from robust_adp.app.observables import learner_observables

from . import _arm, _nondegenerate, _user_plants


def test_function_reference_derivatives_are_the_closed_forms():
    ref = references.FunctionReference(_user_plants.chirp_reference, {"a": 2.0, "w": 3.0})
    for t in (0.0, 0.4, 1.7):
        signals = ref.signals(jnp.array([t]))
        np.testing.assert_allclose(signals.position, [2 * np.sin(3 * t), np.cos(t**2)], atol=1e-15)
        np.testing.assert_allclose(
            signals.velocity, [6 * np.cos(3 * t), -2 * t * np.sin(t**2)], atol=1e-14
        )
        np.testing.assert_allclose(
            signals.acceleration,
            [-18 * np.sin(3 * t), -2 * np.sin(t**2) - 4 * t**2 * np.cos(t**2)],
            atol=1e-13,
        )
    np.testing.assert_array_equal(ref.vector_field(ref.init()), [1.0])


def test_the_arm_tracks_a_function_reference_as_it_tracks_the_exosystem():
    """The arm study without its learner, its exosystem reference replaced by the same circle
    as a function of time: the plant follows the same trajectory, to the solver's error."""
    loop = _arm.loop("arm_rise", "learner.kind=none", "probing.kind=none")
    swapped = eqx.tree_at(
        lambda l: l.reference,
        loop,
        references.FunctionReference(_user_plants.circle_reference, {"a": 3.0}),
    )
    options = dict(_arm.solver(rtol=1e-10, atol=1e-10), sample_dt=0.01, output_dt=0.1)
    ours = _arm.simulate(swapped, 1.0, **options).final_state.plant
    theirs = _arm.simulate(loop, 1.0, **options).final_state.plant
    np.testing.assert_allclose(ours.q, theirs.q, rtol=1e-7)
    np.testing.assert_allclose(ours.dq, theirs.dq, rtol=1e-6)


def test_polynomial_basis_lists_every_monomial_once_in_order():
    basis = learning.PolynomialBasis(variables=(0, 2), degree=3)
    x = jnp.array([2.0, 100.0, 3.0])
    a, b = 2.0, 3.0
    expected = [a * a, a * b, b * b, a**3, a * a * b, a * b * b, b**3]
    np.testing.assert_array_equal(basis(x), expected)
    assert basis.size == 7
    # Degree 2 over the first n components is the quadratic basis.
    quadratic = learning.QuadraticBasis(dim=3)
    np.testing.assert_array_equal(
        learning.PolynomialBasis(variables=(0, 1, 2), degree=2)(x), quadratic(x)
    )


def test_polynomial_basis_size_and_jacobian_at_the_origin():
    basis = learning.PolynomialBasis(variables=(0, 1, 2, 3), degree=4, min_degree=1)
    count = sum(
        len(list(itertools.combinations_with_replacement(range(4), d))) for d in range(1, 5)
    )
    assert basis.size == count == 69
    jac = basis.jacobian(jnp.zeros(4))
    assert np.all(np.isfinite(jac))
    np.testing.assert_array_equal(jac[:4], np.eye(4))  # the linear terms
    np.testing.assert_array_equal(jac[4:], 0.0)


@pytest.mark.parametrize(
    "fields, message",
    [
        (dict(variables=(), degree=2), "variables: must be a non-empty list"),
        (dict(variables=(0, 0), degree=2), "variables: lists an index twice"),
        (dict(variables=(0,), degree=0), "degree: must be a positive integer"),
        (dict(variables=(0,), degree=2, min_degree=3), "min_degree: must be at most degree"),
    ],
    ids=["no-variables", "repeated-variable", "degree-zero", "min-above-degree"],
)
def test_bad_polynomial_bases_are_refused(fields, message):
    with pytest.raises(ValueError, match=message):
        learning.PolynomialBasis(**fields)


def test_a_user_basis_from_a_config(configs_dir):
    from robust_adp.app.config import load_config

    basis = (
        "learner.basis={kind='function', function='tests._user_plants:cubic_terms', num_terms=3}"
    )
    sizes = [
        "learner.critic_weights0=[0.0, 0.0, 0.0]",
        "learner.actor_weights0=[0.0, 0.0, 0.0]",
        "learner.covariance0=[1.0, 1.0, 1.0]",
        "metrics.ideal_weights=[0.0, 0.0, 0.0]",
    ]
    loop = load_config(configs_dir / "arm_rise.toml", [basis, *sizes]).loop
    assert loop.learner.basis.size == 3
    np.testing.assert_array_equal(loop.learner.basis(jnp.array([2.0, 3.0])), [4.0, 18.0, 27.0])
    with pytest.raises(ConfigError, match="^learner.basis.function: must name a function"):
        load_config(
            configs_dir / "arm_rise.toml",
            ["learner.basis={kind='function', function=3, num_terms=3}"],
        )
    with pytest.raises(ValueError, match="returned shape \\(3,\\), num_terms says \\(2,\\)"):
        learning.FunctionBasis(_user_plants.cubic_terms, 2)(jnp.ones(2))


def test_a_user_basis_vmaps_over_stacked_loops():
    """Function fields are static, so loops holding them stack under `jax.vmap`."""
    basis = learning.FunctionBasis(_user_plants.cubic_terms, 3)
    ref = references.FunctionReference(_user_plants.circle_reference, {"a": 3.0})
    stacked = jax.vmap(lambda a: eqx.tree_at(lambda r: r.parameters["a"], ref, a))(jnp.arange(2.0))
    positions = jax.vmap(lambda r: r.signals(jnp.array([0.5])).position)(stacked)
    np.testing.assert_allclose(positions[1], 1.0 * np.array([np.sin(0.5), np.cos(0.5)]))
    assert basis.size == 3 and isinstance(radp.learning.FunctionBasis, type)


def test_function_probing_is_its_function_until_the_switch_off():
    from robust_adp import probing

    signal = probing.FunctionProbing(_user_plants.squared_sine_probing, 2.0, {"a": 3.0})
    for t in (0.0, 0.7, 1.999):
        expected = 3.0 * np.array([np.sin(t) ** 2 * np.cos(t), np.sin(3 * t)])
        np.testing.assert_allclose(signal(t), expected, rtol=1e-14, atol=1e-15)
    np.testing.assert_array_equal(signal(2.0), [0.0, 0.0])
    np.testing.assert_array_equal(signal.jump_times(), [2.0])
    with pytest.raises(ValueError, match="t_off: must be non-negative"):
        probing.FunctionProbing(_user_plants.squared_sine_probing, -1.0, {"a": 3.0})


def test_an_integer_switch_off_time_is_a_floating_jump_time():
    """diffrax refuses integer jump times: a `t_off` given as 4 is kept as 4.0."""
    from robust_adp import probing

    for signal in (
        probing.FunctionProbing(_user_plants.squared_sine_probing, 4, {"a": 1.0}),
        probing.SumOfSinusoidsProbing([[1.0]], [[2.0]], 4),
        probing.ThesisArmProbing(t_off=4),
    ):
        assert jnp.issubdtype(signal.jump_times().dtype, jnp.floating), type(signal).__name__


# --- Away from the special cases: a start time other than zero, the size boundary -------------


def test_a_function_reference_starts_its_clock_at_its_t0():
    """`z(0) = [t0]`, and the signals at the clock `z` are those of `r` at `t = z`: with
    `t0 = 1.25` the first reference is `r(1.25)`, not `r(0)`."""
    t0 = _nondegenerate.T0
    ref = references.FunctionReference(_user_plants.chirp_reference, {"a": 2.0, "w": 3.0}, t0=t0)
    np.testing.assert_array_equal(ref.init(), [t0])
    signals = ref.signals(ref.init())
    np.testing.assert_allclose(signals.position, [2 * np.sin(3 * t0), np.cos(t0**2)], atol=1e-15)
    np.testing.assert_allclose(
        signals.velocity, [6 * np.cos(3 * t0), -2 * t0 * np.sin(t0**2)], atol=1e-14
    )


def _term_value(label: str, values: dict) -> float:
    """The product a term's label names: factors `name` or `name^power` separated by spaces
    (the thesis arm's `cos q2` is one factor)."""
    product = 1.0
    for factor in label.replace("cos q2", "cos(q2)").split(" "):
        name, _, power = factor.partition("^")
        product *= values[name] ** int(power or "1")
    return product


def test_polynomial_basis_labels_are_its_monomials_in_combinations_order():
    """Variables out of order and degrees 1..3: the labels are the monomials over the named
    components in `itertools.combinations_with_replacement` order (by degree), and each
    label evaluates to its term."""
    names = ("a", "b", "c", "d")
    basis = learning.PolynomialBasis(variables=(3, 0, 2), degree=3, min_degree=1)
    expected = []
    for degree in (1, 2, 3):
        for combo in itertools.combinations_with_replacement([names[i] for i in (3, 0, 2)], degree):
            powers = {name: combo.count(name) for name in dict.fromkeys(combo)}
            expected.append(" ".join(n if k == 1 else f"{n}^{k}" for n, k in powers.items()))
    labels = basis.term_labels(names)
    assert list(labels) == expected and len(labels) == basis.size
    assert labels[3:6] == ("d^2", "d a", "d c") and labels[-1] == "c^3"
    x = np.array([1.3, -0.7, 2.1, 0.4])
    values = dict(zip(names, x, strict=True))
    np.testing.assert_allclose(basis(jnp.asarray(x)), [_term_value(t, values) for t in labels])


@pytest.mark.parametrize(
    "basis, size",
    [
        (learning.PolynomialBasis(variables=(0, 3), degree=2), 4),
        (learning.PolynomialBasis(variables=(2, 1), degree=3, min_degree=1), 3),
        (learning.QuadraticBasis(dim=3), 3),
        (learning.ThesisArmBasis(), 6),
        (learning.ThesisVesselBasis(), 9),
    ],
    ids=["polynomial-0-3", "polynomial-2-1", "quadratic", "thesis-arm", "thesis-vessel"],
)
def test_a_basis_refuses_a_state_one_entry_too_short(basis, size):
    """JAX clamps an out-of-range index, so a basis checks the size of `X` itself: the size
    it needs is accepted, one entry fewer is refused."""
    assert basis(jnp.arange(1.0, size + 1.0)).shape == (basis.size,)
    with pytest.raises(ValueError, match=f"needs X of size (at least )?{size}, got {size - 1}"):
        basis(jnp.arange(1.0, size))


def test_polynomial_basis_gathers_its_variables_in_the_order_given():
    """`variables = (2, 0)`: the monomials of `(x2, x0)` in that order,
    `[x2^2, x2 x0, x0^2]`, at a state whose entries all differ."""
    basis = learning.PolynomialBasis(variables=(2, 0), degree=2)
    x = jnp.array([3.0, 100.0, 5.0])
    np.testing.assert_array_equal(basis(x), [25.0, 15.0, 9.0])
    jac = np.asarray(basis.jacobian(x))
    np.testing.assert_array_equal(jac, [[0.0, 0.0, 10.0], [5.0, 0.0, 3.0], [6.0, 0.0, 0.0]])


@pytest.mark.parametrize(
    "basis, size",
    [
        (learning.ThesisArmBasis(), 6),
        (learning.ThesisVesselBasis(), 9),
        (learning.QuadraticBasis(dim=3), 4),
        (learning.PolynomialBasis(variables=(1, 2), degree=4), 3),
    ],
    ids=["thesis-arm-3.38", "thesis-vessel-4.30", "quadratic", "polynomial"],
)
def test_every_shipped_basis_labels_its_terms(basis, size):
    """Each label of a shipped basis, read as a product of the named components of `X`
    (with the arm's `cos q2 = cos(X6 - X2)`), is that term of `psi` at a random `X`."""
    names = tuple(f"x{k}" for k in range(size))
    x = np.random.default_rng(5).normal(size=size)
    values = dict(zip(names, x, strict=True)) | {"cos(q2)": np.cos(x[-1] - x[1])}
    labels = basis.term_labels(names)
    assert len(labels) == basis.size == len(set(labels))
    np.testing.assert_allclose(
        basis(jnp.asarray(x)), [_term_value(t, values) for t in labels], rtol=1e-14
    )


def test_a_function_basis_takes_names_for_its_terms(configs_dir):
    from robust_adp.app.config import load_config

    names = ("x1^2", "x1 x2^2", "x2^3")
    basis = learning.FunctionBasis(_user_plants.cubic_terms, 3, names=list(names))
    assert basis.term_labels(("e", "s")) == names
    assert learning.FunctionBasis(_user_plants.cubic_terms, 3).term_labels(("e", "s")) is None
    for bad, message in [
        (names[:2], "names: must have num_terms = 3 entries, got 2"),
        (("a", "a", "b"), "names: names a term twice"),
        (("a", "", "b"), "names: must be a list of non-empty strings"),
    ]:
        with pytest.raises(ValueError, match=message):
            learning.FunctionBasis(_user_plants.cubic_terms, 3, names=bad)
    basis = (
        "learner.basis={kind='function', function='tests._user_plants:cubic_terms', "
        "num_terms=3, names=['x1^2', 'x1 x2^2', 'x2^3']}"
    )
    sizes = [
        "learner.critic_weights0=[0.0, 0.0, 0.0]",
        "learner.actor_weights0=[0.0, 0.0, 0.0]",
        "learner.covariance0=[1.0, 1.0, 1.0]",
        "metrics.ideal_weights=[0.0, 0.0, 0.0]",
    ]
    learner = load_config(configs_dir / "arm_rise.toml", [basis, *sizes]).loop.learner
    declared = learner_observables(learner, ("e_q1", "e_q2", "s_q1", "s_q2", "q1_ref", "q2_ref"))
    assert declared["state.critic_weights"].dimension.labels == names
    unnamed = eqx.tree_at(
        lambda l: l.basis, learner, learning.FunctionBasis(_user_plants.cubic_terms, 3)
    )
    weights = learner_observables(unnamed, ("e",))["state.actor_weights"]
    assert weights.dimension.coordinate_labels(3) == ("W1", "W2", "W3")
