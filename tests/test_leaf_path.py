"""`leaf_path`: resolving dotted paths on Module trees and setting traced values."""

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from robust_adp._custom_types import Array
from robust_adp._leaf_path import LeafPath, leaf_path
from robust_adp.controllers import RISE
from robust_adp.plants import TwoLinkArm


class Gains(eqx.Module):
    k: Array
    m: Array


class Sim(eqx.Module):
    dt: float = eqx.field(static=True)
    solver: str = eqx.field(static=True, default="tsit5")


class Loop(eqx.Module):
    gains: Gains
    sim: Sim
    c: Array
    flag: Array
    count: Array
    name: str
    fn: Callable
    python_float: float


def _double(x):
    return 2 * x


def _loop():
    return Loop(
        gains=Gains(k=jnp.array([1.0, 2.0, 3.0]), m=jnp.arange(6.0).reshape(2, 3)),
        sim=Sim(dt=0.01),
        c=jnp.array(0.5),
        flag=jnp.array(True),
        count=jnp.array([1, 2]),
        name="arm",
        fn=_double,
        python_float=1.5,
    )


def _arrays_only():
    return Gains(k=jnp.array([1.0, 2.0, 3.0]), m=jnp.arange(6.0).reshape(2, 3))


def test_resolve_fields():
    p = leaf_path(_loop(), "gains.m.1.2")
    assert p == LeafPath(path="gains.m.1.2", attributes=("gains", "m"), index=(1, 2))
    assert leaf_path(_loop(), "gains.k").index == ()
    hash(p)  # static-friendly
    assert jax.tree_util.tree_leaves(p) == []


def test_get():
    tree = _loop()
    np.testing.assert_array_equal(leaf_path(tree, "gains.k").get(tree), [1.0, 2.0, 3.0])
    assert leaf_path(tree, "gains.k.1").get(tree) == 2.0
    assert leaf_path(tree, "gains.m.1.2").get(tree) == 5.0
    np.testing.assert_array_equal(leaf_path(tree, "gains.m.1").get(tree), [3.0, 4.0, 5.0])
    assert leaf_path(tree, "c").get(tree) == 0.5


def test_set_whole_element_matrix_row():
    tree = _loop()
    new = leaf_path(tree, "gains.k").set(tree, jnp.array([7.0, 8.0, 9.0]))
    np.testing.assert_array_equal(new.gains.k, [7.0, 8.0, 9.0])
    new = leaf_path(tree, "gains.k.1").set(tree, 10.0)
    np.testing.assert_array_equal(new.gains.k, [1.0, 10.0, 3.0])
    new = leaf_path(tree, "gains.m.1.2").set(tree, -1.0)
    np.testing.assert_array_equal(new.gains.m, [[0.0, 1.0, 2.0], [3.0, 4.0, -1.0]])
    new = leaf_path(tree, "gains.m.0").set(tree, jnp.array([9.0, 8.0, 7.0]))
    np.testing.assert_array_equal(new.gains.m, [[9.0, 8.0, 7.0], [3.0, 4.0, 5.0]])
    new = leaf_path(tree, "c").set(tree, 2.0)
    assert new.c == 2.0 and new.c.shape == ()
    # Everything else is carried over, non-array leaves included.
    assert new.name == "arm" and new.fn is _double and new.sim.dt == 0.01
    # The original is unchanged.
    np.testing.assert_array_equal(tree.gains.k, [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(tree.gains.m, np.arange(6.0).reshape(2, 3))
    assert tree.c == 0.5


def test_scalar_broadcast_and_dtype():
    tree = _loop()
    new = leaf_path(tree, "gains.k").set(tree, 4.0)
    np.testing.assert_array_equal(new.gains.k, [4.0, 4.0, 4.0])
    new = leaf_path(tree, "gains.m").set(tree, 1.0)
    np.testing.assert_array_equal(new.gains.m, np.ones((2, 3)))
    new = leaf_path(tree, "gains.m.1").set(tree, 2.0)
    np.testing.assert_array_equal(new.gains.m, [[0.0, 1.0, 2.0], [2.0, 2.0, 2.0]])
    # dtype follows the leaf.
    tree32 = Gains(k=jnp.ones(3, jnp.float32), m=jnp.ones((2, 3)))
    new = leaf_path(tree32, "k").set(tree32, np.float64(2.0))
    assert new.k.dtype == jnp.float32
    new = leaf_path(tree32, "m.0.0").set(tree32, 3)
    assert new.m.dtype == jnp.float64 and new.m[0, 0] == 3.0


def test_value_of_wrong_shape():
    tree = _loop()
    with pytest.raises(ValueError, match=r"gains\.k: a value of shape \(2,\) does not fit"):
        leaf_path(tree, "gains.k").set(tree, jnp.ones(2))


def test_vmap_over_values():
    tree = _arrays_only()
    values = jnp.array([10.0, 20.0, 30.0, 40.0])
    p = leaf_path(tree, "k.1")
    out = jax.vmap(lambda v: p.set(tree, v))(values)
    assert out.k.shape == (4, 3) and out.m.shape == (4, 2, 3)
    np.testing.assert_array_equal(out.k[:, 1], values)
    np.testing.assert_array_equal(out.k[:, 0], jnp.ones(4))
    # A whole-leaf broadcast, and a tree with non-array leaves through filter_vmap.
    out = jax.vmap(lambda v: leaf_path(tree, "m").set(tree, v).m)(values)
    np.testing.assert_array_equal(out, values[:, None, None] * jnp.ones((4, 2, 3)))
    loop = _loop()
    out = eqx.filter_vmap(lambda v: leaf_path(loop, "gains.m.0.1").set(loop, v))(values)
    np.testing.assert_array_equal(out.gains.m[:, 0, 1], values)
    assert out.name == "arm"


def test_grad_and_jvp():
    tree = _arrays_only()
    p = leaf_path(tree, "k.1")

    def f(x):
        t = p.set(tree, x)
        return jnp.sum(t.k**2) + jnp.sum(jnp.sin(t.m))

    x = 1.7
    np.testing.assert_allclose(jax.grad(f)(x), 2 * x)
    primal, tangent = jax.jvp(f, (x,), (1.0,))
    np.testing.assert_allclose(primal, 1.0 + x**2 + 9.0 + np.sum(np.sin(np.arange(6.0))))
    np.testing.assert_allclose(tangent, 2 * x)

    # A scalar broadcast into the whole matrix: d/dx sum(sin(x) * ones(2, 3)) = 6 cos(x).
    q = leaf_path(tree, "m")
    g = jax.grad(lambda x: jnp.sum(jnp.sin(q.set(tree, x).m)))(x)
    np.testing.assert_allclose(g, 6 * np.cos(x))


def test_no_retrace():
    tree = _arrays_only()
    p = leaf_path(tree, "m.1.0")
    traces = 0

    @jax.jit
    def f(x):
        nonlocal traces
        traces += 1
        t = p.set(tree, x)
        return jnp.sum(t.m * t.k)

    np.testing.assert_allclose(f(2.0), 0 * 1 + 1 * 2 + 2 * 3 + 2.0 * 1 + 4 * 2 + 5 * 3)
    np.testing.assert_allclose(f(-3.0), 0 * 1 + 1 * 2 + 2 * 3 - 3.0 * 1 + 4 * 2 + 5 * 3)
    assert traces == 1


def test_rise_and_arm():
    rise = RISE(ks=jnp.array([210.0, 210.0]), alpha=jnp.array([9.3, 149.0]), beta=5.0)
    arm = TwoLinkArm(zeta=jnp.array([5.0, 1.0, 1.0, 1.2, 9.81]))
    tree = Gains(k=rise, m=arm)  # any Module holds them

    p = leaf_path(rise, "ks")
    np.testing.assert_array_equal(p.set(rise, 100.0).ks, [100.0, 100.0])
    np.testing.assert_array_equal(rise.ks, [210.0, 210.0])
    assert leaf_path(rise, "beta").set(rise, 2.0).beta == 2.0

    p = leaf_path(tree, "m.zeta.4")
    assert p.get(tree) == 9.81
    new = p.set(tree, 1.62)
    np.testing.assert_array_equal(new.m.zeta, [5.0, 1.0, 1.0, 1.2, 1.62])
    assert isinstance(new.m, TwoLinkArm) and isinstance(new.k, RISE)

    # The set value reaches the plant's maths, differentiably.
    q = jnp.array([0.3, 0.2])
    gravity = jax.jit(lambda z: p.set(tree, z).m.gravity(q))
    np.testing.assert_allclose(gravity(1.62), arm.gravity(q) - (9.81 - 1.62) * jnp.cos(0.5))
    dg = jax.jacfwd(lambda z: p.set(tree, z).m.gravity(q))(9.81)
    np.testing.assert_allclose(dg, [np.cos(0.5), np.cos(0.5)])

    with pytest.raises(ValueError, match=r"k\.kz: RISE has no field 'kz' \(fields: ks, alpha"):
        leaf_path(tree, "k.kz")
    with pytest.raises(ValueError, match=r"m\.zeta\.7: index 7 is out of range for shape \(5,\)"):
        leaf_path(tree, "m.zeta.7")
    with pytest.raises(ValueError, match=r"m\.zeta\.0\.1: too many indices for shape \(5,\)"):
        leaf_path(tree, "m.zeta.0.1")
    with pytest.raises(ValueError, match=r"^k: is a RISE, not a numeric leaf; name one"):
        leaf_path(tree, "k")
    with pytest.raises(ValueError, match=r"m\.dof: TwoLinkArm has no field 'dof'"):
        leaf_path(tree, "m.dof")


def test_aliased_leaves():
    # tree_at replaces by position, not identity: a leaf shared by two fields stays shared
    # only where it is not set.
    shared = jnp.array([1.0, 2.0, 3.0])
    tree = Gains(k=shared, m=shared)
    new = leaf_path(tree, "k.0").set(tree, 5.0)
    np.testing.assert_array_equal(new.k, [5.0, 2.0, 3.0])
    np.testing.assert_array_equal(new.m, [1.0, 2.0, 3.0])


@pytest.mark.parametrize(
    "path, message",
    [
        ("gains.kz", r"gains\.kz: Gains has no field 'kz' \(fields: k, m\)"),
        ("nope", r"nope: Loop has no field 'nope' \(fields: gains, sim, c, "),
        ("gains.k.3", r"gains\.k\.3: index 3 is out of range for shape \(3,\)"),
        ("gains.m.2", r"gains\.m\.2: index 2 is out of range for shape \(2, 3\)"),
        ("gains.m.1.3", r"gains\.m\.1\.3: index 3 is out of range for shape \(2, 3\)"),
        ("gains.k.0.1", r"gains\.k\.0\.1: too many indices for shape \(3,\)"),
        ("c.0", r"c\.0: too many indices for shape \(\)"),
        ("gains.k.x", r"gains\.k\.x: 'x' is not an index; gains\.k is an array of shape"),
        ("gains.k.-1", r"gains\.k\.-1: '-1' is not an index"),
        ("gains.0", r"gains\.0: Gains has no field '0'"),
        ("gains", r"^gains: is a Gains, not a numeric leaf; name one of its fields"),
        ("sim", r"^sim: is a Sim, not a numeric leaf"),
        ("sim.dt", r"sim\.dt: is a static field of Sim; it cannot be swept or tuned"),
        ("sim.solver.x", r"sim\.solver\.x: is a static field of Sim"),
        ("name", r"^name: is not a numeric array leaf \(got str\)"),
        ("fn", r"^fn: is not a numeric array leaf \(got function\)"),
        ("python_float", r"python_float: is not a numeric array leaf \(got float\)"),
        ("flag", r"^flag: is not a numeric array leaf \(got bool array\)"),
        ("count.0", r"count\.0: is not a numeric array leaf \(got int\d+ array\)"),
        ("name.x", r"name\.x: name is not a Module or an array \(got str\)"),
        ("", r"empty path"),
        ("  ", r"empty path"),
        ("gains..k", r"gains\.\.k: empty part"),
        ("gains.k.", r"gains\.k\.: empty part"),
        (".gains", r"\.gains: empty part"),
    ],
)
def test_errors(path, message):
    with pytest.raises(ValueError, match=message):
        leaf_path(_loop(), path)
