"""The on-disk cache of traced functions (`robust_adp._export_cache`): a loaded function
gives the traced one's results bit for bit for any argument values, its key changes with
everything that changes the trace, and what it cannot describe or export is traced as usual.
The CLI's use of it, across processes, is tested in test_cli."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from robust_adp import _export_cache as export_cache
from robust_adp._custom_types import Array


class Gain(eqx.Module):
    k: Array = eqx.field(converter=jnp.asarray)
    power: int = eqx.field(static=True)


def response(gain, x, scale):
    return {"y": gain.k * x**gain.power * scale, "total": jnp.sum(jnp.sin(x))}


def reference(gain, x, scale):
    return eqx.filter_jit(response)(gain, x, scale)


@pytest.fixture
def trusted(monkeypatch):
    """This module's function and class count as versioned code (by default only the
    package's own and its dependencies' do)."""
    monkeypatch.setattr(
        export_cache, "_TRUSTED_MODULES", export_cache._TRUSTED_MODULES + ("tests",)
    )
    monkeypatch.setattr(export_cache, "_PREPARED", {})


def fresh_process(monkeypatch):
    """Forget what this process prepared, as a new process would."""
    monkeypatch.setattr(export_cache, "_PREPARED", {})


def small_arguments():
    return Gain(jnp.ones(3), power=2), jnp.arange(3.0)


def assert_same(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
        assert np.asarray(x).dtype == np.asarray(y).dtype


def test_loaded_function_reproduces_traced_one_for_new_values(trusted, monkeypatch, tmp_path):
    x = jnp.linspace(0.0, 1.0, 5)
    gain = Gain(jnp.array([1.5, -2.0, 0.5, 3.0, 1.0]), power=3)
    stored = export_cache.prepare(response, gain, x, 2.0, directory=tmp_path)
    assert stored.status == "stored"
    assert len(list(tmp_path.glob("*.jaxexport"))) == 1
    assert_same(stored(gain, x, 2.0), reference(gain, x, 2.0))

    fresh_process(monkeypatch)
    other_gain, other_x = Gain(-gain.k * 7.0, power=3), x + 0.25
    loaded = export_cache.prepare(response, other_gain, other_x, 2.0, directory=tmp_path)
    assert loaded.status == "hit"
    assert_same(loaded(other_gain, other_x, 2.0), reference(other_gain, other_x, 2.0))


def test_key_follows_what_changes_the_trace(trusted, monkeypatch):
    x = jnp.ones(4)
    gain = Gain(jnp.ones(4), power=2)
    key = export_cache.cache_key(response, (gain, x, 2.0))
    # Array values are traced, so they leave the key unchanged.
    assert export_cache.cache_key(response, (Gain(gain.k * 3, 2), -x, 2.0)) == key
    changed = [
        (Gain(gain.k, power=3), x, 2.0),  # a static field
        (gain, x, 2.5),  # a Python float (static under filter_jit)
        (gain, jnp.ones(5), 2.0),  # a shape
        (gain, jnp.ones(4, jnp.float32), 2.0),  # a dtype
        (Gain(jnp.asarray(1.0), 2), x, 2.0),  # weak (from a Python scalar) vs strong type
        (gain, np.ones(4), 2),  # int vs float static
    ]
    for args in changed:
        assert export_cache.cache_key(response, args) != key, args
    assert export_cache.cache_key(reference, (gain, x, 2.0)) != key

    monkeypatch.setattr(export_cache, "_source_digest", lambda: "edited source")
    assert export_cache.cache_key(response, (gain, x, 2.0)) != key
    monkeypatch.undo()
    monkeypatch.setattr(
        export_cache, "_TRUSTED_MODULES", export_cache._TRUSTED_MODULES + ("tests",)
    )
    import equinox._errors

    monkeypatch.setattr(equinox._errors, "EQX_ON_ERROR", "breakpoint")
    assert export_cache.cache_key(response, (gain, x, 2.0)) != key


def test_what_cannot_be_described_is_traced_as_usual(tmp_path, monkeypatch):
    monkeypatch.setattr(export_cache, "_PREPARED", {})
    gain, x = small_arguments()
    # A class from outside the versioned packages: its source could change unseen.
    prepared = export_cache.prepare(response, gain, x, 1.0, directory=tmp_path)
    assert prepared.status.startswith("uncached: cannot describe tests.test_export_cache.")
    assert_same(prepared(gain, x, 1.0), reference(gain, x, 1.0))
    assert not list(tmp_path.iterdir())
    with pytest.raises(export_cache._NotDescribable):
        export_cache.describe(lambda y: y)
    scale = 2.0
    with pytest.raises(export_cache._NotDescribable):
        export_cache.describe(lambda y: scale * y)
    assert export_cache.describe(jnp.sin).startswith("function:jax")
    assert export_cache.describe(jax.nn.relu) == "function:jax._src.nn.functions.relu"


def with_callback(gain, x, scale):
    jax.debug.callback(lambda v: None, x)
    return response(gain, x, scale)


def test_what_cannot_be_exported_is_traced_as_usual(trusted, tmp_path):
    gain, x = small_arguments()
    prepared = export_cache.prepare(with_callback, gain, x, 1.0, directory=tmp_path)
    assert prepared.status.startswith("uncached: ")
    assert_same(prepared(gain, x, 1.0), reference(gain, x, 1.0))
    assert not list(tmp_path.glob("*.jaxexport"))


def test_damaged_file_is_replaced(trusted, monkeypatch, tmp_path):
    gain, x = small_arguments()
    export_cache.prepare(response, gain, x, 1.0, directory=tmp_path)
    (path,) = tmp_path.glob("*.jaxexport")
    path.write_bytes(b"not an export")
    fresh_process(monkeypatch)
    prepared = export_cache.prepare(response, gain, x, 1.0, directory=tmp_path)
    assert prepared.status == "stored"
    assert_same(prepared(gain, x, 1.0), reference(gain, x, 1.0))
    fresh_process(monkeypatch)
    assert export_cache.prepare(response, gain, x, 1.0, directory=tmp_path).status == "hit"


def test_without_directory_is_filter_jit():
    gain, x = small_arguments()
    prepared = export_cache.prepare(response, gain, x, 1.0, directory=None)
    assert prepared.status == "off"
    assert_same(prepared(gain, x, 1.0), reference(gain, x, 1.0))


def test_unwritable_directory_is_reported_not_raised(trusted, tmp_path):
    gain, x = small_arguments()
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    prepared = export_cache.prepare(response, gain, x, 1.0, directory=blocker / "cache")
    assert prepared.status.startswith(f"uncached: cannot write {blocker / 'cache'}")
    assert_same(prepared(gain, x, 1.0), reference(gain, x, 1.0))
