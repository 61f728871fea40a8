"""Config values as affine directions in a closed loop's array leaves."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..config import ConfigError, build_loop, validate
from ._spec import SpecError, set_value


def affine_directions(raw: dict, paths: dict[str, str], values: dict[str, float]):
    """For each named config path, the change of the loop's array leaves per unit change of
    the config value, stacked along a leading axis (one row per name, in order).

    Configs map values onto leaves affinely (diagonals, broadcasts, block placement): then
    `leaves(value + d) = leaves(value) + d * direction`, which makes a config value a
    differentiable coordinate of the loop. This is checked with a second step; a path that
    does not map linearly raises `SpecError`.
    """
    base = eqx.filter(build_loop(validate(raw)), eqx.is_array)
    rows = []
    for name, path in paths.items():
        value = values[name]
        step = 1e-3 * max(abs(value), 1.0)
        try:
            one, two = (
                eqx.filter(
                    build_loop(validate(set_value(raw, path, value + k * step))), eqx.is_array
                )
                for k in (1, 2)
            )
        except ConfigError as error:
            raise SpecError(f"{name!r}: cannot perturb {path} ({error})") from None
        slope = jax.tree.map(lambda a, b, h=step: (b - a) / h, base, one)
        slope2 = jax.tree.map(lambda a, b, h=step: (b - a) / (2 * h), base, two)
        if not all(
            np.allclose(x, y, rtol=1e-6, atol=1e-9)
            for x, y in zip(jax.tree.leaves(slope), jax.tree.leaves(slope2), strict=True)
        ):
            raise SpecError(
                f"{name!r}: {path} does not map linearly onto the loop; "
                "only affine parameters can be differentiated through the config"
            )
        rows.append(slope)
    return jax.tree.map(lambda *xs: jnp.stack(xs), *rows)
