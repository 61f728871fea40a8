"""Sweep axes: two axes may not set the same element of a leaf."""

import jax.numpy as jnp
import pytest

from robust_adp._axes import Grid, MonteCarlo, Uniform, Zip, variants

from .test_leaf_path import Gains


def _gains():
    return Gains(k=jnp.array([1.0, 2.0, 3.0]), m=jnp.arange(6.0).reshape(2, 3))


@pytest.mark.parametrize(
    "axes, message",
    [
        (
            [Grid("k", [1.0, 2.0]), Grid("k", [3.0], name="again")],
            "again: sets k, which axis k also",
        ),
        ([Grid("k", [1.0]), Grid("k.0", [2.0])], "k.0: sets k.0, which axis k also sets"),
        ([Grid("m.1", [1.0]), Grid("m.1.2", [2.0])], "m.1.2: sets m.1.2, which axis m.1 also"),
        (
            [Zip((Grid("k.1", [1.0]), Grid("k", [2.0])))],
            "k: sets k, which axis k.1 also",
        ),
        (
            [Grid("m", [1.0]), MonteCarlo(2, (Uniform("m.0.0", 0.0, 1.0),))],
            "m.0.0: sets m.0.0, which axis m also",
        ),
    ],
    ids=["same-path", "leaf-and-element", "row-and-element", "within-a-zip", "grid-and-draw"],
)
def test_overlapping_axes_are_refused(axes, message):
    with pytest.raises(ValueError) as info:
        variants(_gains(), axes)
    assert str(info.value).startswith(message), str(info.value)


def test_disjoint_elements_of_one_leaf_are_accepted():
    names, paths, values = variants(
        _gains(),
        [Grid("k.0", [1.0, 2.0]), Grid("k.1", [3.0]), Grid("m.0", [4.0]), Grid("m.1.2", [5.0])],
    )
    assert names == ["k.0", "k.1", "m.0", "m.1.2"]
    assert values.shape == (2, 4)


def test_a_batch_beyond_the_variant_limit_is_refused_before_drawing():
    """10^11 draws would need 800 GB; the count is checked before anything is allocated."""
    axes = [Grid("k.0", [1.0, 2.0]), MonteCarlo(10**11, (Uniform("k.1", 0.0, 1.0),))]
    with pytest.raises(ValueError, match="make 2e\\+11 variants, more than the 1e\\+08"):
        variants(_gains(), axes)


def test_grid_values_must_be_finite():
    with pytest.raises(ValueError, match="k: values must be finite, got inf"):
        Grid("k", [1.0, float("inf")])


def test_the_variants_are_the_product_of_the_axes_the_last_fastest():
    """Against `itertools.product` of each axis's own rows (a grid's values, a zip's tuples,
    the Monte Carlo draws, which `variants` makes alone for that axis with the same seed)."""
    import itertools

    import numpy as np

    grid = Grid("k.0", [1.0, 2.0, 3.0])
    pair = Zip((Grid("k.1", [4.0, 5.0]), Grid("m.0.0", [6.0, 7.0])))
    draws = MonteCarlo(4, (Uniform("m.1.1", 0.0, 1.0), Uniform("m.1.2", -1.0, 0.0)), seed=3)
    rows = {
        "grid": [[v] for v in grid.values],
        "zip": [[4.0, 6.0], [5.0, 7.0]],
        "draws": variants(_gains(), [draws])[2].tolist(),
    }
    names, _, values = variants(_gains(), [grid, pair, draws])
    assert names == ["k.0", "k.1", "m.0.0", "m.1.1", "m.1.2"]
    expected = [
        a + b + c for a, b, c in itertools.product(rows["grid"], rows["zip"], rows["draws"])
    ]
    np.testing.assert_array_equal(values, expected)
    # Another order of the factors: the product follows it.
    _, _, values = variants(_gains(), [draws, grid])
    expected = [c + a for c, a in itertools.product(rows["draws"], rows["grid"])]
    np.testing.assert_array_equal(values, expected)
