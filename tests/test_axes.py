"""Sweep axes: two axes may not set the same element of a leaf."""

import jax.numpy as jnp
import numpy as np
import pytest
import scipy.stats

from robust_adp._axes import (
    Grid,
    LogUniform,
    MonteCarlo,
    Normal,
    Percent,
    Uniform,
    Zip,
    dimensions,
    variants,
)
from robust_adp.app._axis_tables import AxesTables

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
    from robust_adp.app._axis_tables import RandomParamTable

    table = RandomParamTable(path="k.0", loguniform=(1e-4, 1.0))
    _, _, values = variants(_gains(), [MonteCarlo(4000, (table.axis(),), seed=3)])
    drawn = values[:, 0]
    assert drawn.min() >= 1e-4 and drawn.max() <= 1.0
    counts = [np.sum((drawn >= 10.0**-k) & (drawn < 10.0 ** (1 - k))) for k in (4, 3, 2, 1)]
    assert all(abs(c - 1000) < 5 * 27 for c in counts), counts
    for low, high in ((0.0, 1.0), (-1.0, 1.0), (2.0, 1.0)):
        with pytest.raises(ValueError, match="loguniform needs 0 < low <= high"):
            RandomParamTable(path="k.0", loguniform=(low, high))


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


# --- Every distribution away from its special case (std = 1, a unit interval) ----------------

DRAWS = 20_000


def _draws(params, seed=4, samples=DRAWS):
    _, _, values = variants(_gains(), [MonteCarlo(samples, tuple(params), seed)])
    return values


@pytest.mark.parametrize(
    "param, distribution",
    [
        (Normal("k.0", mean=2.0, std=3.0), scipy.stats.norm(loc=2.0, scale=3.0)),
        (Normal("k.0", mean=-1.0, std=0.25), scipy.stats.norm(loc=-1.0, scale=0.25)),
        (Uniform("k.0", low=-3.0, high=5.0), scipy.stats.uniform(loc=-3.0, scale=8.0)),
        # k.1 is 2.0 in `_gains`: within +/- 30 %.
        (Percent("k.1", percent=30.0), scipy.stats.uniform(loc=1.4, scale=1.2)),
        (LogUniform("k.0", low=0.02, high=50.0), scipy.stats.loguniform(0.02, 50.0)),
    ],
    ids=["normal-std-3", "normal-std-quarter", "uniform", "percent", "loguniform"],
)
def test_monte_carlo_draws_follow_their_distribution(param, distribution):
    """Kolmogorov-Smirnov against SciPy's distribution with the stated parameters (a normal
    axis drawn with `std**2` or `sqrt(std)` as its scale, a uniform one on the wrong interval,
    a percent one about another base, are each rejected at p < 1e-10)."""
    values = _draws([param])[:, 0]
    assert values.shape == (DRAWS,)
    assert scipy.stats.kstest(values, distribution.cdf).pvalue > 1e-3
    low, high = distribution.support()
    assert np.all((values >= low) & (values <= high))


def test_the_draws_of_one_monte_carlo_axis_are_independent_and_seeded():
    params = [Normal("k.0", 0.0, 2.0), Uniform("k.1", 0.0, 1.0), Percent("k.2", 10.0)]
    values = _draws(params)
    correlation = np.corrcoef(values.T)
    np.testing.assert_allclose(correlation, np.eye(3), atol=0.03)
    np.testing.assert_array_equal(_draws(params), values)
    assert not np.any(_draws(params, seed=5) == values)
    # k.2 is 3.0: the percent draw is about it.
    assert np.all(np.abs(values[:, 2] - 3.0) <= 0.3) and np.ptp(values[:, 2]) > 0.59


def test_a_spec_table_reads_normal_as_mean_and_std():
    """`normal = [mean, std]`, `uniform = [low, high]`, `percent = p` in a spec's
    `[monte_carlo]` table are the axes with those parameters."""
    tables = AxesTables.model_validate(
        {
            "monte_carlo": {
                "samples": 7,
                "seed": 12,
                "param": [
                    {"path": "k.0", "normal": [2.0, 3.0]},
                    {"path": "k.1", "uniform": [-1.0, 4.0], "name": "u"},
                    {"path": "k.2", "percent": 15.0},
                ],
            }
        }
    )
    (axis,) = tables.axes()
    assert axis == MonteCarlo(
        7,
        (Normal("k.0", 2.0, 3.0), Uniform("k.1", -1.0, 4.0, "u"), Percent("k.2", 15.0)),
        12,
    )


def test_grid_and_monte_carlo_factors_form_a_product_with_the_samples_fastest():
    names, _, values = variants(
        _gains(),
        [Grid("k.0", [10.0, 20.0]), MonteCarlo(3, (Uniform("k.1", 0.0, 1.0),), seed=1)],
    )
    assert names == ["k.0", "k.1"]
    np.testing.assert_array_equal(values[:, 0], [10.0, 10.0, 10.0, 20.0, 20.0, 20.0])
    np.testing.assert_array_equal(values[:3, 1], values[3:, 1])
    assert len(set(values[:3, 1])) == 3


def test_the_names_of_axes_and_draws_name_the_dimensions_and_coordinates():
    axes = [
        Grid("k.0", [1.0, 2.0], name="first"),
        Zip((Grid("m.0.0", [1.0, 2.0, 3.0]), Grid("m.1.1", [4.0, 5.0, 6.0], name="d")), "pair"),
        MonteCarlo(
            4,
            (
                Uniform("k.1", 0.0, 1.0, "u"),
                Normal("k.2", 0.0, 1.0, "n"),
                Percent("m.0.1", 5.0),
                LogUniform("m.1.0", 0.1, 10.0, "g"),
            ),
        ),
    ]
    names, _, values = variants(_gains(), axes)
    assert names == ["first", "m.0.0", "d", "u", "n", "m.0.1", "g"]
    assert values.shape == (2 * 3 * 4, 7)
    found = [(d.name, d.size, d.coordinates, d.kind) for d in dimensions(axes)]
    assert found == [
        ("first", 2, ("first",), "grid"),
        ("pair", 3, ("m_0_0", "d"), "zip"),
        ("sample", 4, ("u", "n", "m_0_1", "g"), "sample"),
    ]


def test_a_normal_axis_of_zero_std_draws_its_mean():
    # std = 0 is a fixed value (documented as `std >= 0`); a negative std is refused.
    draws = Normal("k.0", mean=1.5, std=0.0).draw(np.random.default_rng(3), 5, None)
    np.testing.assert_array_equal(draws, np.full(5, 1.5))
    with pytest.raises(ValueError, match="std >= 0"):
        Normal("k.0", mean=1.5, std=-1.0)


def test_an_unnamed_axis_is_named_by_the_last_attribute_of_its_path():
    # The examples of `short_name`'s docstring: the leaf's own name, then its element indices.
    grid = dimensions([Grid("controller.ks0", (1.0, 2.0)), Grid("plant.zeta.0", (1.0,))])
    assert [d.name for d in grid] == ["ks0", "zeta_0"]
