"""The reference generators against their formulas, with a dense non-symmetric generator and
an offset (the shipped arm's generator is a rotation with no offset)."""

import jax.numpy as jnp
import numpy as np

from robust_adp import references

from . import _nondegenerate


def test_a_linear_exosystem_with_a_dense_generator_and_an_offset():
    """`z' = S z + c`, position `z`, velocity `S z + c`, acceleration `S (S z + c)`."""
    generator = _nondegenerate.asymmetric(3, seed=61)
    offset, initial = np.array([0.4, -1.3, 0.2]), np.array([1.0, 2.0, -0.5])
    exosystem = references.LinearExosystem(generator, offset, initial)
    np.testing.assert_array_equal(exosystem.init(), initial)
    z = np.array([0.3, -0.8, 1.7])
    velocity = generator @ z + offset
    np.testing.assert_allclose(exosystem.vector_field(jnp.asarray(z)), velocity, rtol=1e-14)
    signals = exosystem.signals(jnp.asarray(z))
    np.testing.assert_array_equal(signals.position, z)
    np.testing.assert_allclose(signals.velocity, velocity, rtol=1e-14)
    np.testing.assert_allclose(signals.acceleration, generator @ velocity, rtol=1e-14)
