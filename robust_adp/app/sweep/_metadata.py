"""The CF attributes of a sweep's results: `units` and `long_name` of every variable.

Units come from what the loop's components declare (`_run.observables`): the RMSE has the
units of the tracking error it is taken over, the energy those of the plant input, a swept
initial condition those of its state. Where the channels a quantity sums over have different
units, `units` lists them in channel order, comma-separated (as `trajectory.nc` does for such
variables). A swept leaf whose component declares no units (a gain, a plant parameter) gets
`"1"`: its number as the config writes it.
"""

import numpy as np

from ...sweep import Dimension

_LONG_NAMES = {
    "rmse": "RMS tracking error (3.44)",
    "energy": "control energy E_T (3.45): sum of |input| over samples and channels",
    "critic_weight_error": "critic weight error |Wc - W| (3.46)",
    "actor_weight_error": "actor weight error |Wa - W| (3.46)",
    "observer_convergence_time": "observer convergence time",
    "num_steps": "accepted solver steps",
    "num_events": "events (covariance resets)",
    "status": "outcome of the variant: ok, non_finite, step_limit, failed, invalid or '' (not run)",
    "invalid_reason": "why the variant's values are refused ('' where they are not)",
    "final_critic_weights": "critic weights Wc at the end",
    "final_actor_weights": "actor weights Wa at the end",
    "ideal_weights": "ideal weights W the weight errors are measured against",
    "sample": "Monte Carlo sample",
    "base": "label of the base config",
    "weight": "weight of the value-function basis, labelled by the term it multiplies",
    "critic_weight": "critic weight index",
    "actor_weight": "actor weight index",
    "parameter": "swept parameter",
    "time": "time",
}


def _joined(units) -> str | None:
    """One units string for channels of `units` (a string, a tuple per channel, or None)."""
    if units is None:
        return None
    if isinstance(units, str):
        return units
    if any(u is None for u in units):
        return None
    return units[0] if len(set(units)) == 1 else ", ".join(units)


def _selected(units, components) -> str | None:
    if isinstance(units, tuple) and components is not None:
        units = tuple(units[int(k)] for k in np.ravel(components))
    return _joined(units)


def _leaf_units(declared: dict, path: str) -> str | None:
    """The declared units of the swept leaf `path`: an initial condition's state observable
    (`initial.q.0`: the plant state `q`'s first channel), None for any other leaf."""
    parts = path.split(".")
    if parts[0] != "initial" or len(parts) < 2:
        return None
    observable = declared.get(f"state.plant.{parts[1]}")
    if observable is None:
        return None
    units = observable.units
    if isinstance(units, tuple):
        index = [int(p) for p in parts[2:] if p.isdigit()]
        return units[index[0]] if len(index) == 1 and index[0] < len(units) else _joined(units)
    return units


def _per(numerator: str, denominator: str) -> str:
    if denominator == "1":
        return numerator
    if numerator == "1":
        return f"1/({denominator})"
    return f"({numerator})/({denominator})"


def result_attributes(loop, metrics, dimensions: list[Dimension]) -> dict[str, dict[str, str]]:
    """`{name: {"units", "long_name"}}` for the variables and coordinates a sweep of `loop`
    over `dimensions` can hold (those it does not hold are ignored by `apply_attributes`)."""
    from .._run import observables

    declared = observables(loop)

    def units_of(key: str, fallback: str = "1") -> str:
        observable = declared.get(key)
        return (_joined(observable.units) if observable else None) or fallback

    error = declared.get("signals.tracking_error")
    error_units = _selected(error.units, metrics.error_components) if error else None
    out = {key: {"long_name": text, "units": "1"} for key, text in _LONG_NAMES.items()}
    out["rmse"]["units"] = error_units or "1"
    out["energy"]["units"] = units_of("signals.plant_input")
    out["observer_convergence_time"]["units"] = "s"
    out["time"]["units"] = "s"
    for key in ("critic", "actor"):
        weights = units_of(f"state.learner.{key}_weights")
        out[f"final_{key}_weights"]["units"] = weights
        out[f"{key}_weight_error"]["units"] = weights
    out["ideal_weights"]["units"] = out["final_critic_weights"]["units"]
    parameter_units = []
    for dimension in dimensions:
        if dimension.kind == "zip":
            out[dimension.name] = {"long_name": f"zip group {dimension.name}", "units": "1"}
        for name, path in zip(dimension.coordinates, dimension.paths, strict=True):
            units = _leaf_units(declared, path) or "1"
            parameter_units.append(units)
            out[name] = {"long_name": f"swept value of {path}", "units": units}
    for key in ("rmse", "energy", "critic_weight_error", "actor_weight_error"):
        per = [_per(out[key]["units"], u) for u in parameter_units]
        out[f"d_{key}"] = {
            "long_name": f"derivative of {key} with respect to each swept parameter",
            "units": per[0] if len(set(per)) == 1 else ", ".join(per),
        }
    for key, observable in declared.items():
        if key.startswith("state."):
            name = "trajectory." + key.removeprefix("state.")
            out[name] = {
                "long_name": observable.long_name,
                "units": _joined(observable.units) or "1",
            }
    return out


def apply_attributes(dataset, attributes: dict[str, dict[str, str]]):
    """`dataset` with `units` and `long_name` on every variable and coordinate: from
    `attributes`, else those it has (a channel dimension's), else its name and `"1"`."""
    for name, variable in dataset.variables.items():
        given = attributes.get(name, {})
        default = variable.attrs.get("long_name", name.replace("_", " "))
        variable.attrs["long_name"] = given.get("long_name", default)
        variable.attrs["units"] = given.get("units", variable.attrs.get("units", "1"))
    return dataset
