"""Sweep axes: two axes may not set the same element of a leaf."""

import jax.numpy as jnp
import numpy as np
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


def test_a_loguniform_draw_is_uniform_in_the_logarithm():
    """`loguniform = [1e-4, 1]`: every draw inside, and each of the four decades holds a
    quarter of 4000 draws (within 5 binomial standard deviations, sqrt(4000 * 3/16) = 27)."""
    from robust_adp._axis_tables import RandomParamTable

    table = RandomParamTable(path="k.0", loguniform=(1e-4, 1.0))
    _, _, values = variants(_gains(), [MonteCarlo(4000, (table.axis(),), seed=3)])
    drawn = values[:, 0]
    assert drawn.min() >= 1e-4 and drawn.max() <= 1.0
    counts = [np.sum((drawn >= 10.0**-k) & (drawn < 10.0 ** (1 - k))) for k in (4, 3, 2, 1)]
    assert all(abs(c - 1000) < 5 * 27 for c in counts), counts
    for low, high in ((0.0, 1.0), (-1.0, 1.0), (2.0, 1.0)):
        with pytest.raises(ValueError, match="loguniform needs 0 < low <= high"):
            RandomParamTable(path="k.0", loguniform=(low, high))
