import jax
import jax.numpy as jnp
import numpy as np
import pytest

from robust_adp._linalg import definiteness_margin, inv_small, solve_small


@pytest.mark.parametrize("n", [1, 2, 3, 4])
def test_inv_small_matches_numpy(n):
    rng = np.random.default_rng(n)
    m = rng.normal(size=(n, n)) + n * np.eye(n)
    np.testing.assert_allclose(inv_small(jnp.asarray(m)), np.linalg.inv(m), rtol=1e-12)
    b = rng.normal(size=n)
    np.testing.assert_allclose(solve_small(jnp.asarray(m), b), np.linalg.solve(m, b), rtol=1e-12)


def _random_symmetric(rng, n, smallest):
    """A symmetric matrix with random eigenvectors and smallest eigenvalue `smallest`."""
    q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    eigenvalues = np.concatenate([[smallest], smallest + rng.uniform(0.1, 30.0, n - 1)])
    return (q * eigenvalues) @ q.T


def test_definiteness_margin_has_the_sign_of_the_smallest_eigenvalue():
    rng = np.random.default_rng(0)
    for smallest in [-5.0, -1e-3, 1e-3, 0.7, 12.0]:
        for _ in range(20):
            m = _random_symmetric(rng, 12, smallest)
            margin = float(definiteness_margin(jnp.asarray(m)))
            assert np.isfinite(margin)
            assert np.sign(margin) == np.sign(np.linalg.eigvalsh(m)[0])


def test_definiteness_margin_bounds_a_positive_smallest_eigenvalue_from_above():
    rng = np.random.default_rng(4)
    for _ in range(20):
        m = _random_symmetric(rng, 8, rng.uniform(0.1, 5.0))
        assert float(definiteness_margin(jnp.asarray(m))) >= np.linalg.eigvalsh(m)[0] - 1e-12


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_definiteness_margin_vanishes_with_the_smallest_eigenvalue_and_has_its_slope(seed):
    """Along `M(t) = A - t I` the smallest eigenvalue of `M` is `lambda_1(A) - t`: the margin
    vanishes at `t = lambda_1(A)` with slope -1 there (the last pivot alone is steeper: 3000
    times on the arm study's covariance)."""
    rng = np.random.default_rng(seed)
    a = jnp.asarray(_random_symmetric(rng, 12, 3.0))
    margin = jax.jit(lambda t: definiteness_margin(a - t * jnp.eye(12)))
    lo, hi = 0.0, 5.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if margin(mid) > 0 else (lo, mid)
    root = float(np.linalg.eigvalsh(np.asarray(a))[0])
    assert lo == pytest.approx(root, abs=1e-10)
    assert float(jax.grad(margin)(root)) == pytest.approx(-1.0, rel=1e-6)
    h = 1e-5
    assert float(margin(root - h)) == pytest.approx(h, rel=1e-3)
    assert float(margin(root + h)) == pytest.approx(-h, rel=1e-3)


def test_definiteness_margin_of_a_diagonal_matrix_is_its_smallest_entry():
    for entries in ([3.0, 1.0, 18.0], [3.0, 18.0, 1.0], [2.5]):
        assert float(definiteness_margin(jnp.diag(jnp.array(entries)))) == min(entries)
