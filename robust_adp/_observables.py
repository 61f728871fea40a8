"""What a recorded signal is: the long name, units and channel labels a component declares."""

from typing import NamedTuple


class Observable(NamedTuple):
    """The meaning of one recorded signal, for the trajectory's attributes and the figures.

    **Arguments:**

    - `long_name`: what the signal is, in words (`"joint angle"`).
    - `units`: one unit for every channel or one per channel, in UDUNITS spelling (`"rad"`,
      `"rad/s"`, `"N m"`; `"1"` for a dimensionless signal); None where the component does
      not know them.
    - `labels`: one label per channel, or a symbol the channels are numbered after (`"q"`:
      `q1, q2, ...`).
    - `estimates`: for an estimate, the loop signal it estimates (`"lumped_uncertainty"`,
      `"disturbance"`); the figures draw it against that signal.
    """

    long_name: str
    units: str | tuple[str | None, ...] | None = None
    labels: str | tuple[str, ...] = "x"
    estimates: str | None = None

    def channel_labels(self, n: int) -> tuple[str, ...]:
        """The labels of `n` channels: the declared ones, or the symbol numbered (also where
        the declared labels are not `n`)."""
        if isinstance(self.labels, tuple) and len(self.labels) == n:
            return self.labels
        symbol = self.labels if isinstance(self.labels, str) else "x"
        if symbol[-1:].isdigit():  # e1: e1_1, e1_2
            symbol += "_"
        return tuple(f"{symbol}{k + 1}" for k in range(n))

    def channel_units(self, n: int) -> tuple[str | None, ...]:
        """The unit of each of `n` channels (None: not declared)."""
        if isinstance(self.units, tuple):
            return self.units if len(self.units) == n else (None,) * n
        return (self.units,) * n

    def derived(self, long_name: str, template: str = "{}", units=None) -> "Observable":
        """A signal derived from this one: each label (or the symbol) put into `template`
        (`"e_{}"`: `q1` becomes `e_q1`), the units kept unless `units` are given."""
        if isinstance(self.labels, tuple):
            labels = tuple(template.format(label) for label in self.labels)
        else:
            labels = template.format(self.labels)
        return Observable(long_name, self.units if units is None else units, labels)


class Observables(dict):
    """Observables by key (`"state.q"`, `"input"`, ...); a key nobody declared reads as a
    generic signal named after its last part, so that a component can use what another one
    might not declare."""

    def __missing__(self, key: str) -> Observable:
        name = key.rsplit(".", 1)[-1]
        return Observable(name.replace("_", " "), None, name)


def per_second(units: str | tuple[str, ...] | None) -> str | tuple[str, ...] | None:
    """The units of a rate: `rad` becomes `rad/s`, `1` becomes `1/s`."""
    if units is None:
        return None
    if isinstance(units, tuple):
        return tuple(per_second(unit) for unit in units)
    return f"{units}/s"


def times_second(units: str | tuple[str, ...] | None) -> str | tuple[str, ...] | None:
    """The units of a time integral: `rad` becomes `rad s`."""
    if units is None:
        return None
    if isinstance(units, tuple):
        return tuple(times_second(unit) for unit in units)
    return "s" if units == "1" else f"{units} s"


def concatenated(long_name: str, parts) -> Observable:
    """One signal made of consecutive parts, `parts` a sequence of `(Observable, size)`."""
    labels, units = [], []
    for observable, size in parts:
        labels += observable.channel_labels(size)
        units += observable.channel_units(size)
    return Observable(long_name, tuple(units), tuple(labels))
