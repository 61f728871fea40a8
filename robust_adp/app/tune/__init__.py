"""Tuning as the application runs it: spec files (`TuneSpec`) run into a tuning directory
with its history, best config and figures (`run_tune`)."""

from ._run import run_tune as run_tune
from ._spec import TuneSpec as TuneSpec
from ._spec import read_tune_spec as read_tune_spec
