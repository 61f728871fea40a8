"""What a recorded signal is: the long name, units, channel labels and dimension a component
declares."""

from typing import NamedTuple


def numbered(labels: str | tuple[str, ...], n: int) -> tuple[str, ...]:
    """`n` labels: `labels` where it is a tuple of `n`, else the symbol (`"x"` for a tuple of
    another length) numbered: `q` gives `q1, q2, ...`, `e1` gives `e1_1, e1_2, ...`."""
    if isinstance(labels, tuple) and len(labels) == n:
        return labels
    symbol = labels if isinstance(labels, str) else "x"
    if symbol[-1:].isdigit():  # e1: e1_1, e1_2
        symbol += "_"
    return tuple(f"{symbol}{k + 1}" for k in range(n))


class Dimension(NamedTuple):
    """A dimension that signals of one meaning share in the trajectory dataset, so that they
    align by its labels (`Dimension("joint", "joint of the plant", ("q1", "q2"))`: the joint
    angles, their reference, the joint errors and torques all on `joint`).

    **Arguments:**

    - `name`: the dimension's name (`"joint"`, `"axis"`, `"weight"`).
    - `long_name`: what one entry of it is, in words.
    - `labels`: one label per entry, or a symbol they are numbered after.
    """

    name: str
    long_name: str
    labels: str | tuple[str, ...] = "x"

    def coordinate_labels(self, n: int) -> tuple[str, ...]:
        """The labels of `n` entries (the symbol numbered where the declared ones are not
        `n`)."""
        return numbered(self.labels, n)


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
    - `dimension`: the `Dimension` its channels live on, shared with the signals of the same
      meaning (None: a dimension of its own, `<variable>_dim1`). The further axes of a
      matrix signal are `<name>_column` (one more) or `<name>_2`, `<name>_3`, ....
    - `sign_convention`: how the signal is computed from others, where its sign is a choice
      (`"e1 = q_ref - q"`).
    """

    long_name: str
    units: str | tuple[str | None, ...] | None = None
    labels: str | tuple[str, ...] = "x"
    estimates: str | None = None
    dimension: Dimension | None = None
    sign_convention: str | None = None

    def channel_labels(self, n: int) -> tuple[str, ...]:
        """The labels of `n` channels: the declared ones, or the symbol numbered (also where
        the declared labels are not `n`)."""
        return numbered(self.labels, n)

    def channel_units(self, n: int) -> tuple[str | None, ...]:
        """The unit of each of `n` channels (None: not declared)."""
        if isinstance(self.units, tuple):
            return self.units if len(self.units) == n else (None,) * n
        return (self.units,) * n

    def derived(
        self, long_name: str, template: str = "{}", units=None, sign_convention=None
    ) -> "Observable":
        """A signal derived from this one, on its dimension: each label (or the symbol) put
        into `template` (`"e_{}"`: `q1` becomes `e_q1`), the units kept unless `units` are
        given."""
        if isinstance(self.labels, tuple):
            labels = tuple(template.format(label) for label in self.labels)
        else:
            labels = template.format(self.labels)
        units = self.units if units is None else units
        return Observable(
            long_name, units, labels, dimension=self.dimension, sign_convention=sign_convention
        )


# The metadata conventions of every dataset the package writes.
CONVENTIONS = "CF-1.10"

# The dimensions of the shipped components' signals.
WEIGHT = Dimension("weight", "weight of the value-function basis", "W")
VESSEL_AXIS = Dimension(
    "axis", "degree of freedom of the vessel: x, y, psi (surge, sway, yaw)", ("x", "y", "psi")
)


def joint(coordinates: Observable) -> Dimension:
    """The `joint` dimension of a mechanical plant, labelled as its coordinates `q`."""
    return Dimension("joint", "generalised coordinate (joint) of the plant", coordinates.labels)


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
