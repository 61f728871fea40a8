"""Dotted paths to numeric leaves of a tree of Modules, for `sweep` and `tune`.

A path such as `"controller.ks"`, `"plant.zeta.0"` or `"error_system.a1.1.1"` names Module
fields by attribute (and entries of a dict field, as in `"plant.parameters.m"`) and then,
optionally, indexes into the array leaf with trailing integer parts. A path is resolved and
checked once, in Python, by `leaf_path`; the `LeafPath` it returns is then applied many
times, with concrete or traced values, under `jax.jit`, `jax.vmap`, `jax.grad` and `jax.jvp`.
"""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._custom_types import Array, ArrayLike, PyTree


def _walk(tree, attributes: tuple[str, ...]):
    for name in attributes:
        tree = tree[name] if isinstance(tree, dict) else getattr(tree, name)
    return tree


class LeafPath(eqx.Module):
    """A resolved dotted path: Module attributes, then indices into the array leaf.

    Build it with `leaf_path`, which checks the path against a tree; `get` and `set` then
    apply to that tree or to any tree of the same structure. All fields are static, so a
    `LeafPath` is hashable and can be closed over or passed as a static argument.

    **Arguments:**

    - `path`: the path as written, e.g. `"plant.zeta.0"`.
    - `attributes`: the attribute names walked from the root, e.g. `("plant", "zeta")`.
    - `index`: the indices into the leaf, e.g. `(0,)`; `()` selects the whole leaf.
    """

    path: str = eqx.field(static=True)
    attributes: tuple[str, ...] = eqx.field(static=True)
    index: tuple[int, ...] = eqx.field(static=True, default=())

    def get(self, tree: PyTree) -> Array:
        """The selected value: the whole leaf, or the indexed element or sub-array.

        **Arguments:**

        - `tree`: a tree of the structure the path was resolved on.

        **Returns:**

        A JAX array.
        """
        return jnp.asarray(_walk(tree, self.attributes))[self.index]

    def set(self, tree: PyTree, value: ArrayLike) -> PyTree:
        """A copy of `tree` with the selection replaced by `value`; `tree` is unchanged.

        `value` is cast to the leaf's dtype and broadcast to the selection's shape, so a
        scalar into a vector or matrix selection sets every element. It may be a tracer:
        this works under `jax.jit`, `jax.vmap` over `value`, and `jax.grad` / `jax.jvp`
        with respect to `value`.

        **Arguments:**

        - `tree`: a tree of the structure the path was resolved on.
        - `value`: the new value; a scalar or an array broadcastable to the selection.

        **Returns:**

        The new tree.
        """
        leaf = jnp.asarray(_walk(tree, self.attributes))
        shape = leaf.shape[len(self.index) :]
        value = jnp.asarray(value, leaf.dtype)
        try:
            value = jnp.broadcast_to(value, shape)
        except ValueError:
            raise ValueError(
                f"{self.path}: a value of shape {value.shape} does not fit the selection's "
                f"shape {shape}"
            ) from None
        new_leaf = leaf.at[self.index].set(value) if self.index else value
        return eqx.tree_at(lambda t: _walk(t, self.attributes), tree, new_leaf)

    def overlaps(self, other: "LeafPath") -> bool:
        """Whether the two selections share an element (`controller.ks` and
        `controller.ks.0` do; `controller.ks.0` and `controller.ks.1` do not)."""
        n = min(len(self.index), len(other.index))
        return self.attributes == other.attributes and self.index[:n] == other.index[:n]


def _type_name(x) -> str:
    if isinstance(x, jax.Array | np.ndarray):
        return f"{x.dtype} array"
    return type(x).__name__


def leaf_path(tree: PyTree, path: str) -> LeafPath:
    """Resolve a dotted path on `tree` and check that it names a numeric array leaf.

    Each part names a field of the Module reached so far, until an array leaf is reached;
    any parts after that are non-negative integer indices into the leaf, at most one per
    dimension. All checks happen here, in Python, so that `LeafPath.get` and `LeafPath.set`
    need none under tracing.

    **Arguments:**

    - `tree`: a tree of `equinox.Module`s whose numeric leaves are inexact JAX (or NumPy)
      arrays.
    - `path`: e.g. `"controller.ks"`, `"plant.zeta.0"`, `"error_system.a1.1.1"`.

    **Returns:**

    A `LeafPath`.

    **Raises:**

    `ValueError`, naming the path and what is wrong with it: an empty path or part, a field
    that does not exist or is static, a path that ends at a Module, a leaf that is not an
    inexact array, or an index that is not an integer, is out of range or is one too many.
    """
    if not isinstance(path, str) or not path.strip():
        raise ValueError(f"{path!r}: empty path; name a numeric leaf, e.g. 'controller.ks'")
    parts = path.split(".")
    if any(not part.strip() for part in parts):
        raise ValueError(f"{path}: empty part in the path")
    node = tree
    attributes: list[str] = []
    for i, part in enumerate(parts):
        if isinstance(node, jax.Array | np.ndarray):
            break
        if isinstance(node, dict):
            # A dict of named parameters (a user plant's `parameters`): its keys are parts.
            if part not in node:
                raise ValueError(
                    f"{path}: {'.'.join(parts[:i])} has no entry {part!r} (entries: "
                    f"{', '.join(map(str, node))})"
                )
            node = node[part]
            attributes.append(part)
            continue
        if not isinstance(node, eqx.Module):
            where = ".".join(parts[:i])
            raise ValueError(
                f"{path}: {where} is not a Module or an array (got {_type_name(node)}); it "
                f"has no part {part!r}"
            )
        fields = {f.name: f for f in dataclasses.fields(node)}
        owner = type(node).__name__
        if part not in fields:
            raise ValueError(f"{path}: {owner} has no field {part!r} (fields: {', '.join(fields)})")
        if fields[part].metadata.get("static", False):
            raise ValueError(f"{path}: is a static field of {owner}; it cannot be swept or tuned")
        node = getattr(node, part)
        attributes.append(part)
    else:
        i = len(parts)
    if isinstance(node, eqx.Module):
        raise ValueError(
            f"{path}: is a {type(node).__name__}, not a numeric leaf; name one of its fields"
        )
    if not isinstance(node, jax.Array | np.ndarray) or not jnp.issubdtype(node.dtype, jnp.inexact):
        raise ValueError(f"{path}: is not a numeric array leaf (got {_type_name(node)})")
    shape = node.shape
    index: list[int] = []
    for part in parts[i:]:
        if not part.isdigit():
            raise ValueError(
                f"{path}: {part!r} is not an index; {'.'.join(attributes)} is an array of "
                f"shape {shape}"
            )
        if len(index) == len(shape):
            raise ValueError(f"{path}: too many indices for shape {shape}")
        k = int(part)
        if k >= shape[len(index)]:
            raise ValueError(f"{path}: index {k} is out of range for shape {shape}")
        index.append(k)
    return LeafPath(path=path, attributes=tuple(attributes), index=tuple(index))
