"""The joint tracking error of an Euler-Lagrange plant, shared by the joint-space laws."""

from .. import _checks
from .._custom_types import Array
from ..plants import MechanicalState
from ._base import ControllerInputs


def check_gain(name: str, value, *, allow_zero: bool = False) -> None:
    """A gain is one number for every joint or one entry per joint, positive (or, with
    `allow_zero`, non-negative)."""
    array = _checks.concrete(value)
    if array is not None and array.ndim > 1:
        raise ValueError(f"{name}: must be a number or one entry per joint, got {array.shape}")
    (_checks.non_negative if allow_zero else _checks.positive)(name, value)


def joint_errors(owner: str, inputs: ControllerInputs, gains: dict) -> tuple[Array, Array]:
    """`e = q_ref - q` and `e' = q_ref' - q'` (the thesis's `e1` and `e1'`).

    Raises `ValueError` while the loop is built (shapes are static) if the plant state is not
    a `MechanicalState`, or if one of `gains` (name -> value) has an entry count other than
    the plant's joints.
    """
    state = inputs.plant_state
    if not isinstance(state, MechanicalState):
        raise ValueError(
            f"{owner} acts on joint errors: it needs an Euler-Lagrange plant (a "
            f"MechanicalState), got {type(state).__name__}"
        )
    joints = state.q.shape[0]
    for name, gain in gains.items():
        if gain.ndim == 1 and gain.shape[0] != joints:
            raise ValueError(f"{name}: has {gain.shape[0]} entries, the plant has {joints} joints")
    return inputs.reference.position - state.q, inputs.reference.velocity - state.dq
