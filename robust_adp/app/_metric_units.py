"""The units of a run's scalar metrics, from what the loop's components declare, and each
scalar written with its unit.

The RMSE (3.44) has the units of the tracking-error channels it sums (those of
`metrics.error_components`), the energy (3.45) those of the plant input's channels, the
weight errors (3.46) those of the weights. Where the channels a metric sums have different
units (the vessel's x, y in m and psi in rad), its units are the channels' units in channel
order, comma-separated (as `trajectory.nc` and a sweep's results write them), and the
metric is said to be of mixed units wherever it is printed.
"""

# The metrics that carry a unit, and the observable whose channels each one sums.
_SUMMED = {"rmse": "signals.tracking_error", "energy": "signals.plant_input"}
_WEIGHTS = {
    "critic_weight_error": "state.learner.critic_weights",
    "actor_weight_error": "state.learner.actor_weights",
}


def _joined(units: list[str]) -> str:
    return units[0] if len(set(units)) == 1 else ", ".join(units)


def channel_units(declared: dict, name: str, channels: int, components=None) -> list[str]:
    """The unit of each channel of observable `name` (`unknown` where not declared), those of
    `components` only where given."""
    from ._run import UNKNOWN_UNITS

    observable = declared.get(name)
    units = [None] * channels if observable is None else list(observable.channel_units(channels))
    units = [unit or UNKNOWN_UNITS for unit in units]
    return units if components is None else [units[int(k)] for k in components]


def metric_units(loop, settings, trajectory, keys) -> dict[str, str]:
    """The units of the scalar metrics `keys` of `metrics.json` (`_run.compute_metrics`) of
    `loop` measured with `settings` (`MetricSettings`) on `trajectory`: one unit, the
    channels' units comma-separated where they differ, `unknown` where a component declares
    none."""
    from ._run import observables

    declared = observables(loop)
    channels = {
        "signals.tracking_error": trajectory.tracking_error.shape[-1],
        "signals.plant_input": trajectory.plant_input.shape[-1],
    }
    components = {"signals.tracking_error": settings.error_components}
    out = {}
    for key in keys:
        if key in _SUMMED:
            name = _SUMMED[key]
            units = channel_units(declared, name, channels[name], components.get(name))
        elif key in _WEIGHTS:
            units = channel_units(declared, _WEIGHTS[key], 1)
        elif key == "observer_convergence_time":
            units = ["s"]
        else:
            continue
        out[key] = _joined(units)
    return out


def is_mixed(unit: str | None) -> bool:
    """Whether `unit` is the units of channels of different units (`m, m, rad`)."""
    return unit is not None and ", " in unit


def bracketed(unit: str | None) -> str:
    """A unit as it follows a printed value or a row label: `[rad]`, `[-]` for a
    dimensionless one, `[mixed: m, m, rad]`, `[units not declared]`."""
    from ._run import UNKNOWN_UNITS

    if unit is None:
        return ""
    if is_mixed(unit):
        if UNKNOWN_UNITS in unit.split(", "):
            return "[units not declared]"
        return f"[mixed: {unit}]"
    if unit == UNKNOWN_UNITS:
        return "[units not declared]"
    return "[-]" if unit == "1" else f"[{unit}]"


def with_unit(value, spec: str, unit: str | None) -> str:
    """`value` formatted by `spec`, followed by its unit (`bracketed`) where it has one."""
    text = format(value, spec)
    suffix = bracketed(unit)
    return f"{text} {suffix}" if suffix else text


def mixed_notes(metrics: dict) -> list[str]:
    """One line per metric of `metrics` (as in `metrics.json`) that sums channels of
    different units, saying which and what to set instead."""
    units = metrics.get("units", {})
    notes = []
    rmse = units.get("rmse")
    if is_mixed(rmse):
        channels = rmse.split(", ")
        components = metrics.get("rmse_error_components") or range(len(channels))
        groups: dict[str, list[int]] = {}
        for component, unit in zip(components, channels, strict=True):
            groups.setdefault(unit, []).append(int(component))
        options = " or ".join(f"{indices} ({unit})" for unit, indices in groups.items())
        notes.append(
            f"the RMSE sums errors in {' and '.join(groups)}; to take it over one unit, set "
            f"metrics.error_components = {options}"
        )
    energy = units.get("energy")
    if is_mixed(energy):
        kinds = " and ".join(dict.fromkeys(energy.split(", ")))
        notes.append(
            f"E_T sums inputs in {kinds}; each channel's samples are sample.plant_input in "
            "trajectory.nc"
        )
    return notes
