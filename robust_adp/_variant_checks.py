"""Why a variant of a loop is refused: the checks its constructors would run on its values.

`LeafPath.set` puts values into a loop without calling any constructor, so a sweep or a
tuning run that sets a negative mass would integrate a plant no constructor accepts. Before
it runs, each variant is checked here, in NumPy and Python (nothing is traced): the Module
nearest to each set leaf is built again with the variant's values, wherever the leaf sits
inside its fields (a field, an entry of a dict field such as a user plant's `parameters`,
an element of either), and the plant is checked at the variant's initial state.
"""

import dataclasses

import equinox as eqx
import numpy as np

from ._closed_loop import ClosedLoop
from ._components_fit import check_initial_state
from ._custom_types import PyTree
from ._leaf_path import LeafPath

# The fields of a `ClosedLoop` whose values the plant's check at the initial state reads.
_STATE_CHECKED = ("plant", "model", "initial")


def owner(tree: PyTree, path: LeafPath) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """`(module, inside)`: the attributes from `tree` to the nearest Module that holds the
    leaf of `path`, and the walk from that Module to the leaf (its field, then any dict
    entries): `plant.parameters.b.0` gives `(("plant",), ("parameters", "b"))`."""
    node, last = tree, 0
    for i, name in enumerate(path.attributes):
        if isinstance(node, eqx.Module):
            last = i
        node = node[name] if isinstance(node, dict) else getattr(node, name)
    return path.attributes[:last], path.attributes[last:]


def _replaced(value, keys: tuple[str, ...], index: tuple[int, ...], new: float):
    """A copy of `value` (an array, or dicts down to one) with `new` at entry `keys`,
    element `index` (a scalar into a whole vector sets every element, as `LeafPath.set`)."""
    if keys:
        return {**value, keys[0]: _replaced(value[keys[0]], keys[1:], index, new)}
    array = np.array(value)  # a copy: the loop's own leaf is unchanged
    array[index] = new
    return array


def _first_line(error: Exception) -> str:
    lines = str(error).strip().splitlines()
    return lines[0] if lines else type(error).__name__


def _component(loop, name: str, paths, row, rebuilt: dict):
    """The variant's `loop.<name>`: the Module rebuilt with its values where it owns every
    leaf set in it, else the loop's with the values set (`LeafPath.set` on it alone)."""
    mine = [(p, v) for p, v in zip(paths, row, strict=True) if p.attributes[0] == name]
    if (name,) in rebuilt and all(owner(loop, p)[0] == (name,) for p, _ in mine):
        return rebuilt[(name,)]
    component = getattr(loop, name)
    for path, value in mine:
        inner = path.attributes[1:]
        if inner:
            component = LeafPath(path.path, inner, path.index).set(component, value)
        else:
            component = _replaced(component, (), path.index, value)
    return component


def invalid_reason(loop: PyTree, paths: list[LeafPath], row) -> str:
    """Why the variant of `loop` with `row[j]` at `paths[j]` is refused ("" if it is not).

    That is the first line of the `ValueError` of a Module rebuilt with the variant's values,
    prefixed with where it sits (`controller.ks: must be positive, got ...`), or, for a
    `ClosedLoop` whose plant, model or initial state the variant sets, of the plant's check
    at the variant's initial state (`check_initial_state`: an inertia matrix `M(q0)` that is
    not positive definite). The loop itself is not rebuilt, which would trace all of it
    again: its other checks concern shapes, which `LeafPath.set` keeps.
    """
    owners: dict[tuple[str, ...], list[tuple[tuple[str, ...], LeafPath, float]]] = {}
    for path, value in zip(paths, row, strict=True):
        module, inside = owner(loop, path)
        if module:
            owners.setdefault(module, []).append((inside, path, value))
    rebuilt = {}
    for module_path, leaves in owners.items():
        module = loop
        for name in module_path:
            module = module[name] if isinstance(module, dict) else getattr(module, name)
        arguments = {f.name: getattr(module, f.name) for f in dataclasses.fields(module) if f.init}
        for inside, path, value in leaves:
            field = inside[0]
            arguments[field] = _replaced(arguments[field], inside[1:], path.index, value)
        try:
            rebuilt[module_path] = type(module)(**arguments)
        except ValueError as error:
            return ".".join(module_path) + "." + _first_line(error)
    touched = {p.attributes[0] for p in paths}
    if not isinstance(loop, ClosedLoop) or not touched & {"plant", "model", "initial"}:
        return ""
    # A model that is the plant stays nominal when the plant's values are set.
    separate = loop.model is not loop.plant
    check_plant = bool(touched & {"plant", "initial"})
    check_model = "model" in touched or ("initial" in touched and separate)
    try:
        check_initial_state(
            _component(loop, "initial", paths, row, rebuilt),
            _component(loop, "plant", paths, row, rebuilt) if check_plant else None,
            _component(loop, "model", paths, row, rebuilt) if check_model else None,
        )
    except ValueError as error:
        return _first_line(error)
    return ""
