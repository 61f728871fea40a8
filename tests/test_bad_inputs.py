"""The bad-input corpus: every command refuses a bad config, spec, argument or output directory
cleanly, and before it traces or simulates anything.

Each case asserts exit status 2; on stderr exactly one line, `error: ...`, naming the key or
argument at fault (or, where the command line itself is malformed, click's `Usage:` ... `Error:`
block naming the option); no traceback; and no new file or directory under the case's temporary
directory, which holds its inputs and its `--out`. A fixture turns building a time grid or
calling `diffeqsolve` into a failure, so a case whose error would only be found while simulating
fails at once instead of running. A few cases run as real processes (`python -m robust_adp.app.cli`)
for the interpreter's own exit status and stderr.

Run the corpus, one line per case (`test_<command>[<case>]`), in well under a minute:

    .venv/bin/python -m pytest tests/test_bad_inputs.py -v

One table per command: RUN (configs and `--set`), KINDS, REPRODUCE, SWEEP, MERGE, PLOT, TUNE,
OUT (`--out` under a plain file, in a read-only directory, or a file itself, for each command
that writes) and PROCESS. Bad specs are derived from the shipped ones in sweeps/ and
configs/tuning/ by text edits; an edit whose text the shipped file no longer holds fails its
case, so the corpus follows them. The config cases of tests/test_config.py (BAD_OVERRIDES,
BAD_FILES), which tests/test_cli.py runs through `robust-adp run`, are pushed here through
`sweep` and `tune`.
"""

import dataclasses
import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import diffrax as dfx
import numpy as np
import pytest

import robust_adp.engine._simulate

from .conftest import CONFIGS, ROOT
from .test_cli import invoke
from .test_config import BAD_OVERRIDES, write_bad_file
from .test_outputs import fake_sweep_dir

ARM = CONFIGS / "arm_rise.toml"
GAINS = ROOT / "sweeps" / "arm_tv_rise_gains.toml"
MONTE_CARLO = ROOT / "sweeps" / "arm_monte_carlo.toml"
NDO_SCALE = ROOT / "sweeps" / "vessel_ndo_scale.toml"
TUNING = CONFIGS / "tuning" / "arm_rise_gains.toml"
ROBUST = CONFIGS / "tuning" / "arm_tv_rise_robust.toml"

# A case marked fast (a grid too large to hold, a tuning start outside its box) returns within
# this many seconds: its refusal comes before any allocation or compilation.
FAST_S = 5.0
CORES = os.cpu_count() or 1


# --- what a case is -----------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Derived:
    """A shipped spec with each `(old, new)` edit applied and its `../` paths made absolute."""

    source: Path
    edits: tuple[tuple[str, str], ...] = ()


@dataclasses.dataclass(frozen=True)
class Symlink:
    target: str


@dataclasses.dataclass(frozen=True)
class Directory:
    """An empty directory."""


@dataclasses.dataclass(frozen=True)
class Fifo:
    """A named pipe that nothing writes to: reading it waits forever."""


@dataclasses.dataclass(frozen=True)
class Sparse:
    """A regular file of `size` bytes (zeros, a sparse file: nothing on the disk)."""

    size: int


@dataclasses.dataclass(frozen=True)
class ExtendsChain:
    """A directory of `length` configs, `0.toml` extending `1.toml` and so on, the last
    extending the shipped arm_rise.toml."""

    length: int


@dataclasses.dataclass(frozen=True)
class RunDirectory:
    """A finished run directory, as `robust-adp run` leaves it (its files' contents stand-ins)."""


@dataclasses.dataclass(frozen=True)
class FakeSweep:
    """A finished sweep directory as `robust-adp sweep` leaves it (its store results.zarr, the
    markers of its two blocks of one variant over `ks` in done/, sweep.json), made by the
    sweep's own code without simulating (`test_outputs.fake_sweep_dir`; its spec beside it as
    `<name>.toml`). `values`: the grid axis's values (others: another sweep); `manifest`
    replaces sweep.json's text; `damage`: one of `DAMAGES`, done to it afterwards."""

    values: tuple[float, ...] = (150.0, 210.0)
    manifest: str | None = None
    with_manifest: bool = True
    damage: str | None = None


@dataclasses.dataclass(frozen=True)
class FakeResults:
    """A directory with the results.nc that `robust-adp export` writes from a FakeSweep."""


@dataclasses.dataclass(frozen=True)
class NotResults:
    """A file named like results but not a sweep's: `netcdf` (other variables), `truncated`
    (the first bytes of a real export), `wrong-axis` (a real export naming an absent grid
    axis), `axis-dropped` (a real export without the dimension of its grid axis)."""

    kind: str


@dataclasses.dataclass(frozen=True)
class ShippedConfigs:
    """A copy of the shipped configs/ with files replaced (a string) or removed (None)."""

    changes: tuple[tuple[str, str | None], ...] = ()


@dataclasses.dataclass(frozen=True)
class Case:
    """`robust-adp *args` after writing `files` (name under the case's directory: content).

    Placeholders in args, files and names: {tmp} (the case's directory), {out} ({tmp}/out),
    {arm} (the shipped arm_rise.toml), {file} (a plain file in {tmp}), {ro} (a read-only
    directory in {tmp}), {bad} and {bad_key} (the BAD_FILES config `bad` of
    tests/test_config.py and the key its message names). `names`: what the error must name,
    each a string or a tuple of alternatives. `usage`: click's block instead of one line.
    `fast`: returns within FAST_S. `gap`: what the command does instead, where it does not
    yet refuse the input cleanly (the case is then expected to fail, strictly).
    """

    id: str
    args: tuple[str, ...]
    names: tuple = ()
    files: tuple = ()
    usage: bool = False
    fast: bool = False
    bad: str | None = None
    gap: str | None = None


def case(id, args, names=(), files=None, **kwargs) -> Case:
    names = (names,) if isinstance(names, str) else tuple(names)
    return Case(id, tuple(map(str, args)), names, tuple((files or {}).items()), **kwargs)


def params(table: list[Case]):
    ids = [c.id for c in table]
    assert len(set(ids)) == len(ids), sorted({i for i in ids if ids.count(i) > 1})
    return [
        pytest.param(
            c, id=c.id, marks=() if c.gap is None else pytest.mark.xfail(strict=True, reason=c.gap)
        )
        for c in table
    ]


def sets(overrides) -> list[str]:
    return [arg for override in overrides for arg in ("--set", override)]


# --- RUN: configs and --set ---------------------------------------------------------------

EYE8 = np.eye(8)
LATIN1 = b'description = "caf\xe9"\n'
LOOP = {"loop.toml": Symlink("loop2.toml"), "loop2.toml": Symlink("loop.toml")}
GRID_KEYS = ("sim.t1", "sim.sample_dt", "sim.output_dt")

# (id, config, overrides, names): `robust-adp run configs/<config> --set ...`. Cases that are
# not in tests/test_config.py's BAD_OVERRIDES, which test_cli.py runs already.
# fmt: off
RUN_SETS = [
    # unknown keys at every level (top level, [controller] and [sim] are in BAD_OVERRIDES)
    ("metrics-unknown-key", "arm_rise.toml", ["metrics.bogus=1"], "metrics.bogus"),
    ("plant-unknown-key", "arm_rise.toml", ["plant.mass=1"], "plant.mass"),
    ("reference-unknown-key", "arm_rise.toml", ["reference.amplitude=3"], "reference.amplitude"),
    ("probing-unknown-key", "arm_rise.toml", ["probing.t_on=0"], "probing.t_on"),
    ("covariance-policy-unknown-key", "arm_rise.toml",
     ["learner.covariance_policy={kind='reset', phi0=10.0, phi1=1.0, phi2=0.5}"],
     "learner.covariance_policy.phi2"),
    ("initial-unknown-key-q0", "arm_rise.toml", ["initial.q0=[0.5, 0.0]"], "initial.q0"),
    ("observer-gain-unknown-key", "vessel_ndo.toml", ["observer.gain.poles=[1.0]"],
     "observer.gain.poles"),
    # kind typos: the message lists the known kinds
    ("controller-kind-typo", "arm_rise.toml", ["controller.kind='rsie'"],
     ["controller.kind", "rise", "tv_rise"]),
    ("plant-kind-typo", "arm_rise.toml", ["plant.kind='two_link_amr'"],
     ["plant.kind", "two_link_arm", "surface_vessel"]),
    ("reference-kind-typo", "arm_rise.toml", ["reference.kind='linear_exosytem'"],
     ["reference.kind", "linear_exosystem"]),
    ("disturbance-kind-typo", "arm_rise.toml", ["disturbance.kind='sinusodial'"],
     ["disturbance.kind", "sinusoidal", "zero"]),
    ("probing-kind-typo", "arm_rise.toml", ["probing.kind='thesis'"],
     ["probing.kind", "thesis_arm", "sinusoids"]),
    ("error-system-kind-typo", "arm_rise.toml", ["error_system.kind='sliding'"],
     ["error_system.kind", "sliding_variable", "kinematic"]),
    ("basis-kind-typo", "arm_rise.toml", ["learner.basis='thesis_amr'"],
     ["learner.basis", "thesis_arm", "quadratic"]),
    ("covariance-policy-kind-typo", "arm_rise.toml", ["learner.covariance_policy='rest'"],
     ["learner.covariance_policy", "none", "reset"]),
    ("observer-kind-typo", "vessel_ndo.toml", ["observer.kind='nd0'"], ["observer.kind", "ndo"]),
    # wrong shapes
    ("initial-dq-length-3", "arm_rise.toml", ["initial.dq=[0.9, 0.8, 0.1]"], "initial.dq"),
    ("zeta-length-4", "arm_rise.toml", ["plant.zeta=[5.0, 1.0, 1.0, 1.2]"], "plant.zeta"),
    ("generator-3x3", "arm_rise.toml",
     ["reference.generator=[[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 0.0]]"],
     "reference.generator"),
    ("R-1x2", "arm_rise.toml", ["learner.R=[[0.25, 0.0]]"], "learner.R"),
    ("amplitude-length-3", "arm_rise.toml", ["disturbance.amplitude=[50.0, 50.0, 50.0]"],
     "disturbance."),
    ("covariance0-2x2", "arm_rise.toml", ["learner.covariance0=[[1.0, 0.0], [0.0, 1.0]]"],
     "learner.covariance0"),
    # NaN and inf
    ("rtol-nan", "arm_rise.toml", ["sim.rtol=nan"], "sim.rtol"),
    ("sample-dt-inf", "arm_rise.toml", ["sim.sample_dt=inf"], "sim.sample_dt"),
    ("t0-nan", "arm_rise.toml", ["sim.t0=nan"], "sim.t0"),
    ("beta-nan", "arm_rise.toml", ["controller.beta=nan"], "controller.beta"),
    ("initial-q-inf", "arm_rise.toml", ["initial.q.0=inf"], "initial.q"),
    ("initial-dq-nan", "arm_rise.toml", ["initial.dq.1=nan"], "initial.dq"),
    # non-positive gains
    ("normaliser-negative", "arm_rise.toml", ["learner.normaliser=-1"], "learner.normaliser"),
    ("cost-weight-zero", "arm_rise.toml", ["learner.cost_weight=0"], "learner.cost_weight"),
    ("ka2-negative", "arm_rise.toml", ["learner.ka2=-2"], "learner.ka2"),
    ("q-on-empty", "arm_rise.toml", ["learner.Q_on=[]"], "learner.Q_on"),
    ("plant-parameter-misspelt", "../examples/three_link_arm.toml",
     ["plant.parameters.mass=[2.0, 1.5, 1.0]"], "plant.parameters"),
    ("reference-parameter-misspelt", "../examples/three_link_arm.toml",
     ["reference.parameters.amplitud=[0.5, 0.5, 0.5]"], "reference.parameters"),
    ("q-on-unknown-block", "arm_rise.toml", ["learner.Q_on=['e', 's']"], "learner.Q_on"),
    ("alpha-vector-negative", "arm_rise.toml", ["controller.alpha=[-9.3, 149.0]"],
     "controller.alpha"),
    ("probing-amplitude-negative", "arm_rise.toml", ["probing.amplitude=-75"],
     "probing.amplitude"),
    ("covariance0-entry-zero", "arm_rise.toml", ["learner.covariance0.0=0"],
     "learner.covariance0"),
    # asymmetric or indefinite weight matrices
    ("R-not-symmetric", "arm_rise.toml", ["learner.R.0.1=0.1"], "learner.R"),
    ("covariance0-not-symmetric", "arm_rise.toml",
     [f"learner.covariance0={(EYE8 + np.eye(8, k=1)).tolist()}"], "learner.covariance0"),
    ("covariance0-indefinite", "arm_rise.toml",
     [f"learner.covariance0={np.diag([1.0] * 7 + [-1.0]).tolist()}"], "learner.covariance0"),
    ("Q-indefinite-off-diagonal", "arm_rise.toml", ["learner.Q.0.1=100", "learner.Q.1.0=100"],
     "learner.Q"),
    # zero or negative times and tolerances
    ("rtol-zero", "arm_rise.toml", ["sim.rtol=0"], "sim.rtol"),
    ("atol-negative", "arm_rise.toml", ["sim.atol=-1e-7"], "sim.atol"),
    ("dt-zero", "arm_rise.toml", ["sim.dt=0"], "sim.dt"),
    ("dt-negative-fixed-step", "arm_rise.toml", ["sim.adaptive=false", "sim.dt=-1e-3"],
     "sim.dt"),
    ("max-steps-zero", "arm_rise.toml", ["sim.max_steps=0"], "sim.max_steps"),
    ("max-steps-negative", "arm_rise.toml", ["sim.max_steps=-5"], "sim.max_steps"),
    ("max-events-zero", "arm_rise.toml", ["sim.max_events=0"], "sim.max_events"),
    ("sample-dt-zero", "arm_rise.toml", ["sim.sample_dt=0"], "sim.sample_dt"),
    ("output-dt-negative", "arm_rise.toml", ["sim.output_dt=-0.01"], "sim.output_dt"),
    ("settle-fraction-zero", "arm_rise.toml", ["metrics.settle_fraction=0"],
     "metrics.settle_fraction"),
    # strings or booleans where numbers belong
    ("t1-quoted", "arm_rise.toml", ['sim.t1="0.5"'], "sim.t1"),
    ("max-steps-quoted", "arm_rise.toml", ['sim.max_steps="100"'], "sim.max_steps"),
    ("max-steps-fractional", "arm_rise.toml", ["sim.max_steps=1.5"], "sim.max_steps"),
    ("adaptive-one", "arm_rise.toml", ["sim.adaptive=1"], "sim.adaptive"),
    ("adaptive-yes", "arm_rise.toml", ["sim.adaptive='yes'"], "sim.adaptive"),
    ("rtol-true", "arm_rise.toml", ["sim.rtol=true"], "sim.rtol"),
    ("t1-empty-value", "arm_rise.toml", ["sim.t1="], "sim.t1"),
    # malformed --set
    ("set-empty-key", "arm_rise.toml", ["=1"], "--set"),
    ("set-empty-segment", "arm_rise.toml", ["sim..t1=1"], "--set"),
    ("set-replaces-a-table", "arm_rise.toml", ["sim=3"], "sim"),
    # one key=value per --set: another key or a table header after a line break was dropped
    ("set-holds-a-second-key", "arm_rise.toml", ["sim.t1=0.5\nsim.max_steps=1"],
     ["--set", "sim.t1"]),
    ("set-holds-a-table-header", "arm_rise.toml", ["sim.t1=0.5\n[plant]\nkind='x'"],
     ["--set", "sim.t1"]),
    # nesting beyond Python's recursion limit
    ("set-nested-5000-deep", "arm_rise.toml", ["sim.t1=" + "[" * 5000 + "]" * 5000],
     ["--set", "sim.t1", "nested deeper"]),
    ("set-key-of-5000-parts", "arm_rise.toml", ["a." * 5000 + "b=1"], ["--set", "parts"]),
]

# (id, overrides, names): grids and step budgets that cannot be held, refused at once.
RUN_GRIDS = [
    ("t1-1e308", ["sim.t1=1e308"], [GRID_KEYS]),
    ("t1-1e6", ["sim.t1=1e6"], [GRID_KEYS]),
    ("t1-1e6-fixed-steps", ["sim.t1=1e6", "sim.adaptive=false", "sim.dt=1e-4",
                            "sim.sample_dt=1e6", "sim.output_dt=1e6"],
     [("sim.dt", "sim.max_steps", "sim.t1")]),
]

# (id, files, names): `robust-adp run <the first file>`.
RUN_FILES = [
    ("file-sim-unknown-key", {"child.toml": 'extends = "{arm}"\n[sim]\nt_end = 1.0\n'},
     "sim.t_end"),
    ("file-covariance-policy-unknown-key",
     {"child.toml": 'extends = "{arm}"\n[learner.covariance_policy]\nkind = "reset"\n'
                    "phi0 = 10.0\nphi1 = 1.0\nbogus = 1\n"},
     "learner.covariance_policy.bogus"),
    ("file-initial-unknown-key",
     {"child.toml": 'extends = "{arm}"\n[initial]\nq = [0.5, 0.0]\nddq = [0.0, 0.0]\n'},
     "initial.ddq"),
    ("file-t1-quoted", {"child.toml": 'extends = "{arm}"\n[sim]\nt1 = "0.5"\n'}, "sim.t1"),
    ("file-empty", {"empty.toml": ""}, "plant"),
    ("file-binary", {"binary.toml": b"\x00\x01\x02\x89PNG"}, "binary.toml"),
    ("file-duplicate-key", {"dup.toml": "[sim]\nt1 = 1.0\nt1 = 2.0\n"}, "dup.toml"),
    ("file-not-utf8", {"latin.toml": LATIN1}, "latin.toml"),
    ("file-extends-not-utf8", {"child.toml": 'extends = "latin.toml"\n', "latin.toml": LATIN1},
     "latin.toml"),
    ("file-extends-three-cycle",
     {"a.toml": 'extends = "b.toml"\n', "b.toml": 'extends = "c.toml"\n',
      "c.toml": 'extends = "a.toml"\n'},
     ["a.toml", "cycle"]),
    ("file-symlink-loop", LOOP, "loop.toml"),
    ("file-extends-symlink-loop", {"child.toml": 'extends = "loop.toml"\n', **LOOP}, "loop.toml"),
    ("file-extends-empty-string", {"child.toml": 'extends = ""\n'}, [("child.toml", "extends")]),
    ("file-extends-a-list", {"child.toml": 'extends = ["{arm}"]\n'}, "child.toml"),
    # files that are not regular files, or larger than any config: refused before reading
    ("file-extends-dev-zero", {"child.toml": 'extends = "/dev/zero"\n'},
     ["/dev/zero", "character device"]),
    ("file-extends-a-fifo", {"child.toml": 'extends = "pipe.toml"\n', "pipe.toml": Fifo()},
     ["pipe.toml", "FIFO"]),
    ("file-a-fifo", {"pipe.toml": Fifo()}, ["pipe.toml", "FIFO"]),
    ("file-larger-than-the-limit", {"big.toml": Sparse(64 * 2**20 + 1)}, ["big.toml", "larger"]),
    ("file-nested-5000-deep",
     {"deep.toml": 'extends = "{arm}"\n[sim]\nt1 = ' + "[" * 5000 + "]" * 5000 + "\n"},
     ["deep.toml", "nested deeper"]),
    ("file-nested-100-deep",
     {"deep.toml": 'extends = "{arm}"\n[sim]\nt1 = ' + "[" * 100 + "]" * 100 + "\n"},
     ["deep.toml", "nested deeper"]),
    # plugins that end the process or take a library's name
    ("plugin-calls-sys-exit",
     {"child.toml": 'extends = "{arm}"\nplugins = ["quits.py"]\n',
      "quits.py": "import sys\nsys.exit(0)\n"},
     ["plugins.0", "quits.py", "SystemExit"]),
    ("plugin-raises-system-exit-3",
     {"child.toml": 'extends = "{arm}"\nplugins = ["quits.py"]\n',
      "quits.py": "raise SystemExit(3)\n"},
     ["plugins.0", "SystemExit"]),
    ("plugin-named-like-a-library",
     {"child.toml": 'extends = "{arm}"\nplugins = ["tabnanny.py"]\n',
      "tabnanny.py": "# a plugin whose name is the standard library's tabnanny\n"},
     ["plugins.0", "tabnanny"]),
]
# fmt: on

RUN = [
    *[
        case(id, ["run", CONFIGS / config, *sets(overrides), "--out", "{out}", "--quiet"], names)
        for id, config, overrides, names in RUN_SETS
    ],
    *[
        case(id, ["run", ARM, *sets(overrides), "--out", "{out}", "--quiet"], names, fast=True)
        for id, overrides, names in RUN_GRIDS
    ],
    *[
        case(id, ["run", f"{{tmp}}/{next(iter(files))}", "--out", "{out}"], names, files)
        for id, files, names in RUN_FILES
    ],
    # malformed command lines: click's block
    case(
        "file-extends-chain-of-1500",
        ["run", "{tmp}/chain/0.toml", "--out", "{out}"],
        ["extends", "64"],
        {"chain": ExtendsChain(1500)},
    ),
    case("config-is-a-directory", ["run", CONFIGS, "--out", "{out}"], "CONFIG", usage=True),
    case("config-missing-argument", ["run", "--out", "{out}"], "CONFIG", usage=True),
    case("option-typo", ["run", ARM, "--sett", "sim.t1=1", "--out", "{out}"], "--sett", usage=True),
    case("set-without-argument", ["run", ARM, "--out", "{out}", "--set"], "--set", usage=True),
]


# --- KINDS --------------------------------------------------------------------------------

TABLES = ("controller", "learner.basis", "observer.gain")  # the list of known tables

KINDS = [
    case("table-typo", ["kinds", "learner.bassis"], ["table", "learner.bassis", *TABLES]),
    case("table-capitalised", ["kinds", "Controller"], ["table", "Controller", *TABLES]),
    case("table-empty", ["kinds", ""], ["table", *TABLES]),
    case("table-a-key", ["kinds", "controller.ks"], ["table", "controller.ks"]),
    case("table-a-kind", ["kinds", "tv_rise"], ["table", "tv_rise"]),
    case("extra-argument", ["kinds", "controller", "learner"], "learner", usage=True),
    case("unknown-option", ["kinds", "--all"], "--all", usage=True),
]


# --- REPRODUCE ----------------------------------------------------------------------------

# (id, changes to a copy of configs/ (None: removed), names). Those after the first config
# must be refused before the first study simulates.
# fmt: off
REPRODUCE_CONFIGS = [
    ("first-config-not-toml", {"arm_rise.toml": "[plant\n"}, "arm_rise.toml"),
    ("later-config-bad-gain",
     {"arm_tv_rise.toml": 'extends = "arm_rise.toml"\n[learner]\nkc = -1.0\n'}, "learner.kc"),
    ("last-config-unknown-key",
     {"vessel_ndo.toml": 'extends = "vessel_no_ndo.toml"\n[sim]\nt_end = 1.0\n'}, "sim.t_end"),
    ("second-config-extends-itself", {"arm_tv_rise.toml": 'extends = "arm_tv_rise.toml"\n'},
     "arm_tv_rise.toml"),
    ("config-missing", {"vessel_no_ndo.toml": None}, "vessel_no_ndo.toml"),
]
# fmt: on

REPRODUCE = [
    *[
        case(
            id,
            ["reproduce", "--configs", "{tmp}/configs", "--out", "{out}", "--quiet"],
            names,
            {"configs": ShippedConfigs(tuple(changes.items()))},
        )
        for id, changes, names in REPRODUCE_CONFIGS
    ],
    case(
        "configs-do-not-exist",
        ["reproduce", "--configs", "{tmp}/configs", "--out", "{out}", "--quiet"],
        "{tmp}/configs",
    ),
    case(
        "configs-empty-directory",
        ["reproduce", "--configs", "{tmp}/empty", "--out", "{out}", "--quiet"],
        "{tmp}/empty",
        {"empty": Directory()},
    ),
    case(
        "configs-a-file", ["reproduce", "--configs", ARM, "--out", "{out}"], "--configs", usage=True
    ),
]


# --- SWEEP --------------------------------------------------------------------------------

KS0 = 'path = "controller.ks0"      # a scalar into a vector leaf sets every element'
GAMMA1 = 'path = "controller.gamma1"'
KS0_GRID = "linspace = [100.0, 400.0, 16]"
GAMMA1_GRID = "linspace = [0.5, 1.0, 16]"
GAINS_BASE = 'base = "../configs/arm_tv_rise.toml"'
# arm_tv_rise_gains.toml on the RISE arm: axes over controller.ks (4 values) and gamma1's slot.
ON_RISE = [("arm_tv_rise.toml", "arm_rise.toml"), (KS0, 'path = "controller.ks"'),
           (KS0_GRID, "linspace = [100.0, 400.0, 4]")]  # fmt: skip
Q0 = 'path = "initial.q.0"\nuniform = [0.0, 1.0]'
ZETA0 = 'path = "plant.zeta.0"\npercent = 10.0'
SAMPLES = "samples = 500"
SEED = "seed = 20261213"
LOGSPACE = "logspace = [0.0, 3.0, 16]"
CHUNK = "chunk_size = 32"

# (id, shipped spec, edits, names): `robust-adp sweep <the edited spec>`.
# fmt: off
SWEEP_SPECS = [
    # unknown keys (a top-level one is in test_sweep.py)
    ("axis-unknown-key", GAINS, [('name = "ks0"', 'name = "ks0"\nstep = 10.0')], "axis.0.step"),
    ("output-unknown-key", GAINS, [(CHUNK, CHUNK + "\noutput = {states = true}")],
     "output.states"),
    ("monte-carlo-unknown-key", MONTE_CARLO, [(SEED, SEED + "\nper_base = 2")],
     "monte_carlo.per_base"),
    ("monte-carlo-param-unknown-key", MONTE_CARLO, [(Q0, Q0 + '\nunit = "rad"')],
     "monte_carlo.param.0.unit"),
    # axes on unknown paths and on leaves that are not numbers
    ("axis-unknown-table", GAINS, [(GAMMA1, 'path = "controler.gamma1"')], "controler"),
    ("axis-index-out-of-range", GAINS, [(KS0, 'path = "controller.ks0.2"')], "controller.ks0.2"),
    ("axis-string-leaf", GAINS, [(GAMMA1, 'path = "controller.alpha_argument"')],
     "controller.alpha_argument"),
    ("axis-module-leaf", GAINS, [(GAMMA1, 'path = "learner.basis"')], "learner.basis"),
    ("monte-carlo-unknown-path", MONTE_CARLO, [(ZETA0, ZETA0.replace("zeta", "zetta"))],
     "plant.zetta"),
    # two axes on one path, overlapping axes
    ("axis-same-name-twice", GAINS, [('name = "gamma1"', 'name = "ks0"')], "ks0"),
    ("axis-same-path-two-names", GAINS, [(GAMMA1, 'path = "controller.ks0"')], "controller.ks0"),
    ("axis-overlapping-element", GAINS, [*ON_RISE, (GAMMA1, 'path = "controller.ks.0"')],
     "controller.ks"),
    ("axis-overlapping-monte-carlo", MONTE_CARLO,
     [(SAMPLES, "samples = 4"),
      ("[monte_carlo]", '[[axis]]\npath = "initial.q"\nvalues = [0.1, 0.2]\n\n[monte_carlo]')],
     "initial.q"),
    # values, linspace, logspace
    ("axis-values-empty", GAINS, [(GAMMA1_GRID, "values = []")], "axis.1"),
    ("axis-values-quoted", GAINS, [(GAMMA1_GRID, 'values = ["0.5"]')], "axis.1.values"),
    ("axis-values-nan", GAINS, [(GAMMA1_GRID, "values = [0.5, nan]")], "axis.1.values"),
    ("axis-values-all-invalid", GAINS, [(KS0_GRID, "values = [-100.0, -200.0]")],
     "controller.ks0"),
    ("linspace-two-entries", GAINS, [(KS0_GRID, "linspace = [100.0, 400.0]")],
     "axis.0.linspace"),
    ("linspace-fractional-count", GAINS, [(KS0_GRID, "linspace = [100.0, 400.0, 2.5]")],
     "axis.0.linspace"),
    ("linspace-inf", GAINS, [(KS0_GRID, "linspace = [100.0, inf, 16]")], "axis.0.linspace"),
    ("logspace-negative-count", NDO_SCALE, [(LOGSPACE, "logspace = [0.0, 3.0, -16]")],
     ["axis.0", "logspace"]),
    ("logspace-a-string", NDO_SCALE, [(LOGSPACE, 'logspace = "0:3:16"')], "axis.0.logspace"),
    ("logspace-overflows", NDO_SCALE, [(LOGSPACE, "logspace = [0.0, 400.0, 16]")],
     [("axis.0.logspace", "ndo_scale")]),
    # monte carlo
    ("monte-carlo-zero-samples", MONTE_CARLO, [(SAMPLES, "samples = 0")], "monte_carlo.samples"),
    ("monte-carlo-fractional-samples", MONTE_CARLO, [(SAMPLES, "samples = 2.5")],
     "monte_carlo.samples"),
    ("monte-carlo-seed-quoted", MONTE_CARLO, [(SEED, 'seed = "20261213"')], "monte_carlo.seed"),
    ("distribution-unknown", MONTE_CARLO,
     [(Q0, 'path = "initial.q.0"\ntriangular = [0.0, 0.5, 1.0]')],
     "monte_carlo.param.0.triangular"),
    ("distribution-two-given", MONTE_CARLO, [(Q0, Q0 + "\npercent = 5.0")],
     "monte_carlo.param.0"),
    ("distribution-none-given", MONTE_CARLO, [(Q0, 'path = "initial.q.0"')],
     "monte_carlo.param.0"),
    ("uniform-low-above-high", MONTE_CARLO, [(Q0, 'path = "initial.q.0"\nuniform = [1.0, 0.0]')],
     "monte_carlo.param.0"),
    ("uniform-inf", MONTE_CARLO, [(Q0, 'path = "initial.q.0"\nuniform = [0.0, inf]')],
     "monte_carlo.param.0.uniform"),
    ("normal-negative-std", MONTE_CARLO, [(Q0, 'path = "initial.q.0"\nnormal = [0.5, -0.1]')],
     "monte_carlo.param.0"),
    ("percent-negative", MONTE_CARLO, [(ZETA0, ZETA0.replace("10.0", "-10.0"))],
     "monte_carlo.param.4.percent"),
    # other keys of the spec
    ("name-missing", GAINS, [('name = "arm_tv_rise_gains"', "")], "name"),
    ("chunk-size-zero", GAINS, [(CHUNK, "chunk_size = 0")], "chunk_size"),
    ("stepping-unknown", GAINS, [(CHUNK, CHUNK + '\nstepping = "together"')], "stepping"),
    ("decimate-zero", GAINS, [(CHUNK, CHUNK + "\noutput = {decimate = 0}")], "output.decimate"),
    ("decimate-not-dividing", GAINS,
     [(CHUNK, CHUNK + "\noutput = {trajectories = true, decimate = 3}")], "decimate"),
    ("set-a-string", GAINS, [('set = ["sim.max_steps=200000"]', 'set = "sim.max_steps=200000"')],
     "set"),
    # bad bases and base settings: refused before sweep.json or a chunk is written
    ("base-missing", GAINS, [("arm_tv_rise.toml", "arm_tv_rise_typo.toml")],
     "arm_tv_rise_typo.toml"),
    ("base-second-of-two-missing", MONTE_CARLO, [("../configs/arm_tv_rise.toml", "nowhere.toml")],
     ["tv_rise", "nowhere.toml"]),
    ("spec-set-bad-value", GAINS, [("sim.max_steps=200000", "sim.max_steps=0")], "sim.max_steps"),
    ("spec-set-unknown-key", GAINS, [("sim.max_steps=200000", "sim.max_step=200000")],
     "sim.max_step"),
    # booleans and negative seeds where counts and seeds belong
    ("chunk-size-true", GAINS, [(CHUNK, "chunk_size = true")], "chunk_size"),
    ("decimate-true", GAINS, [(CHUNK, CHUNK + "\noutput = {decimate = true}")],
     "output.decimate"),
    ("monte-carlo-seed-negative", MONTE_CARLO, [(SEED, "seed = -1")], "monte_carlo.seed"),
]

# (id, shipped spec, edits, names, arguments): variants or grids that cannot be held, refused
# at once.
SWEEP_SIZES = [
    ("linspace-count-beyond-memory", GAINS, [(KS0_GRID, f"linspace = [100.0, 400.0, {10**12}]")],
     [("axis.0.linspace", "ks0")], []),
    ("monte-carlo-samples-beyond-memory", MONTE_CARLO, [(SAMPLES, f"samples = {10**11}")],
     "monte_carlo.samples", []),
    ("set-grid-beyond-memory", NDO_SCALE, [], [GRID_KEYS], ["--set", "sim.t1=1e6"]),
]

# (id, --shard value)
SHARDS = [
    ("index-equals-count", "1/1"), ("negative-index", "-1/2"), ("letters", "a/b"),
    ("no-slash", "2"), ("zero-count", "0/0"), ("three-parts", "0/1/2"), ("fractional", "0/2.5"),
    ("empty", ""),
]

# A selection of tests/test_config.py's BAD_OVERRIDES, through `sweep --set` (both arm bases).
SWEEP_OVERRIDES = (
    "unknown-key-in-table", "unknown-controller-kind", "Q-not-symmetric", "kc-negative",
    "t1-nan", "t1-before-t0", "set-without-equals", "set-index-out-of-range",
)
# fmt: on


def sweep(id, source, edits=(), names=(), extra=(), **kwargs) -> Case:
    files = {"spec.toml": Derived(source, tuple(edits))}
    args = ["sweep", "{tmp}/spec.toml", "--out", "{out}", *extra]
    return case(id, args, names, files, **kwargs)


def sweep_spec(id, text, names, **kwargs) -> Case:
    files = {"spec.toml": text}
    return case(id, ["sweep", "{tmp}/spec.toml", "--out", "{out}"], names, files, **kwargs)


SWEEP = [
    *[sweep(*spec) for spec in SWEEP_SPECS],
    *[
        sweep(id, source, edits, names, extra, fast=True)
        for id, source, edits, names, extra in SWEEP_SIZES
    ],
    sweep_spec(
        "monte-carlo-no-params",
        'name = "empty"\nbase = "{arm}"\n[monte_carlo]\nsamples = 2\nparam = []\n',
        "monte_carlo.param",
    ),
    sweep(
        "base-invalid-toml",
        GAINS,
        [(GAINS_BASE, 'base = "{bad}"')],
        "{bad_key}",
        bad="invalid-toml",
    ),
    sweep(
        "base-extends-cycle",
        GAINS,
        [(GAINS_BASE, 'base = "{bad}"')],
        "{bad_key}",
        bad="extends-cycle",
    ),
    *[
        sweep(f"set-{id}", MONTE_CARLO, [], key, sets(overrides))
        for id, _, overrides, key, _ in BAD_OVERRIDES
        if id in SWEEP_OVERRIDES
    ],
    # the spec file itself
    case("spec-missing", ["sweep", "{tmp}/missing.toml", "--out", "{out}"], "missing.toml"),
    sweep_spec("spec-not-toml", "[[axis]\n", "spec.toml"),
    sweep_spec("spec-not-utf8", b'name = "\xff"\n', "spec.toml"),
    case(
        "spec-symlink-loop",
        ["sweep", "{tmp}/loop.toml", "--out", "{out}"],
        "loop.toml",
        LOOP,
    ),
    case("spec-a-directory", ["sweep", "{tmp}", "--out", "{out}"], "SPEC", usage=True),
    # command-line arguments
    *[sweep(f"shard-{id}", NDO_SCALE, [], "--shard", ["--shard", value]) for id, value in SHARDS],
    sweep("cpu-devices-zero", NDO_SCALE, [], "--cpu-devices", ["--cpu-devices", "0"], usage=True),
    sweep(
        "dask-local-more-workers-than-cores",
        NDO_SCALE,
        [],
        ["--dask", f"local:{CORES + 1}", "--force-workers"],
        ["--dask", f"local:{CORES + 1}"],
    ),
    # an --out that holds another kind of output
    case(
        "out-a-finished-run-directory",
        ["sweep", NDO_SCALE, "--out", "{out}"],
        ["--out", "config.toml"],
        {"out": RunDirectory()},
    ),
    case(
        "out-nc-a-file-not-an-export",
        ["sweep", NDO_SCALE, "--out", "{tmp}/notes.nc"],
        ["--out", "notes.nc", "not a sweep's netCDF export"],
        {"notes.nc": "my notes\n"},
    ),
]


# --- MERGE --------------------------------------------------------------------------------


def merge(id, sources, names=(), files=None, **kwargs) -> Case:
    args = ["merge", *(f"{{tmp}}/{source}" for source in sources), "--out", "{out}"]
    return case(id, args, names, files, **kwargs)


# fmt: off
MERGE = [
    merge("different-sweeps", ["a", "b"], "fingerprint",
          {"a": FakeSweep(), "b": FakeSweep(values=(150.0, 260.0))}),
    merge("source-without-sweep-json", ["a", "b"], ["{tmp}/b", "sweep.json"],
          {"a": FakeSweep(), "b": FakeSweep(with_manifest=False)}),
    merge("source-does-not-exist", ["a", "nowhere"], "nowhere", {"a": FakeSweep()}),
    merge("sweep-json-truncated", ["a"], "a/sweep.json",
          {"a": FakeSweep(manifest='{"fingerprint": "aaaa", "na')}),
    merge("sweep-json-empty", ["a"], "a/sweep.json", {"a": FakeSweep(manifest="")}),
    merge("sweep-json-missing-keys", ["a"], ["a/sweep.json", "fingerprint"],
          {"a": FakeSweep(manifest='{"name": "fake"}\n')}),
    merge("sweep-json-not-an-object", ["a"], "a/sweep.json", {"a": FakeSweep(manifest="[1, 2]\n")}),
    merge("store-missing", ["a"], ["{tmp}/a", "results.zarr"],
          {"a": FakeSweep(damage="store-missing")}),
    merge("store-metadata-not-json", ["a"], "a/results.zarr/zarr.json",
          {"a": FakeSweep(damage="store-metadata-not-json")}),
    merge("store-metadata-without-attributes", ["a"], "a/results.zarr/zarr.json",
          {"a": FakeSweep(damage="store-metadata-without-attributes")}),
    merge("store-of-another-sweep", ["a"], ["{tmp}/a", "store"],
          {"a": FakeSweep(damage="store-of-another-sweep")}),
    merge("chunk-not-zarr", ["a"], "rmse",
          {"a": FakeSweep(damage="chunk-not-zarr")}),
    merge("source-a-file", ["a/sweep.json"], "SOURCES", {"a": FakeSweep()}, usage=True),
    case("no-sources", ["merge", "--out", "{out}"], "SOURCES", usage=True),
    case("out-missing", ["merge", "{tmp}/a"], "--out", {"a": FakeSweep()}, usage=True),
]
# fmt: on


# --- PLOT ---------------------------------------------------------------------------------


def plot(id, result, names=(), files=None, **kwargs) -> Case:
    return case(id, ["plot", f"{{tmp}}/{result}", "--out", "{out}"], names, files, **kwargs)


# fmt: off
PLOT = [
    plot("file-missing", "results.nc", "RESULT", usage=True),
    plot("plain-text", "results.nc", "results.nc", {"results.nc": "variant,status\n0,ok\n"}),
    plot("empty-file", "results.nc", "results.nc", {"results.nc": ""}),
    plot("netcdf-without-the-variables", "other.nc", "other.nc",
         {"other.nc": NotResults("netcdf")}),
    plot("netcdf-truncated", "results.nc", "results.nc", {"results.nc": NotResults("truncated")}),
    plot("grid-axis-not-in-the-dataset", "results.nc", ["results.nc", "gamma1"],
         {"results.nc": NotResults("wrong-axis")}),
    plot("grid-axis-dimension-dropped", "results.nc", ["results.nc", "'ks'"],
         {"results.nc": NotResults("axis-dropped")}),
    plot("directory-without-results", "sweep", "results.nc", {"sweep": Directory()}),
    plot("store-unfinished", "sweep", ["sweep/results.zarr", "1 of 2 chunks"],
         {"sweep": FakeSweep(damage="marker-missing")}),
    plot("store-metadata-not-json", "sweep", "sweep/results.zarr/zarr.json",
         {"sweep": FakeSweep(damage="store-metadata-not-json")}),
    plot("store-given-itself-metadata-not-json", "sweep/results.zarr",
         "sweep/results.zarr/zarr.json", {"sweep": FakeSweep(damage="store-metadata-not-json")}),
    plot("chunk-not-zarr", "sweep", "rmse", {"sweep": FakeSweep(damage="chunk-not-zarr")}),
    plot("results-a-fifo", "results.nc", ["results.nc", "not a regular file"],
         {"results.nc": Fifo()}),
]
# fmt: on


# --- EXPORT -------------------------------------------------------------------------------


def export(id, source, names=(), files=None, **kwargs) -> Case:
    return case(id, ["export", f"{{tmp}}/{source}", "{tmp}/export.nc"], names, files, **kwargs)


# fmt: off
EXPORT = [
    export("directory-without-store", "sweep", ["{tmp}/sweep", "results.zarr"],
           {"sweep": Directory()}),
    export("store-unfinished", "sweep", ["{tmp}/sweep", "1 of 2 chunks"],
           {"sweep": FakeSweep(damage="marker-missing")}),
    export("store-metadata-not-json", "sweep", "sweep/results.zarr/zarr.json",
           {"sweep": FakeSweep(damage="store-metadata-not-json")}),
    export("chunk-not-zarr", "sweep", "rmse", {"sweep": FakeSweep(damage="chunk-not-zarr")}),
]
# fmt: on


# --- TUNE ---------------------------------------------------------------------------------

KS = 'name = "ks"\nlog = true\nlower = 1.0\nupper = 2000.0'
BETA = 'name = "beta"\nlog = true\nlower = 0.1\nupper = 100.0'
KS_NAMES = ("ks", "controller.ks", "param.2")
LR = "learning_rate = 0.1 "
TUNING_BASE = 'base = "../arm_rise.toml"'

# (id, shipped spec, edits, names): `robust-adp tune <the edited spec>`.
# fmt: off
TUNE_SPECS = [
    # unknown keys
    ("top-level-unknown-key", TUNING, [("iterations = 40", "iterations = 40\nlearning_rate = 0.1")],
     "learning_rate"),
    ("param-unknown-key", TUNING, [(KS, KS + "\nupper_bound = 10.0")], "param.2.upper_bound"),
    ("objective-unknown-key", TUNING, [("normalise = true", "normalise = true\nrmse_weight = 1.0")],
     "objective.rmse_weight"),
    ("optimizer-unknown-setting", TUNING, [(LR, "momentum = 0.9\n" + LR)], "momentum"),
    ("scenarios-unknown-key", TUNING, [("[optimizer]", "[scenarios]\nsamples = 4\n\n[optimizer]")],
     "scenarios.samples"),
    # parameter and scenario paths
    ("param-non-numeric-kind", TUNING, [('path = "controller.beta"', 'path = "controller.kind"')],
     "controller.kind"),
    ("param-static-flag", TUNING,
     [('path = "controller.beta"', 'path = "controller.subtract_initial"')],
     "controller.subtract_initial"),
    ("param-a-module", TUNING, [('path = "controller.beta"', 'path = "learner"')], "learner"),
    ("param-unknown-table", TUNING, [('path = "controller.beta"', 'path = "planet.zeta.0"')],
     "planet"),
    ("param-index-out-of-range", TUNING,
     [('path = "controller.alpha.1"', 'path = "controller.alpha.2"')], "controller.alpha.2"),
    ("param-overlapping", TUNING,
     [('path = "controller.alpha.1"', 'path = "controller.alpha"\ninitial = 100.0')],
     "controller.alpha"),
    ("param-name-twice", TUNING, [('name = "a1_22"', 'name = "a1_11"')], "a1_11"),
    ("scenario-index-out-of-range", ROBUST, [('path = "initial.dq.0"', 'path = "initial.dq.5"')],
     "initial.dq.5"),
    ("scenario-zero-samples", ROBUST, [("samples = 8", "samples = 0")],
     "scenarios.monte_carlo.samples"),
    # bounds and starting values
    ("lower-above-upper", TUNING, [(KS, KS.replace("1.0", "3000.0"))], [KS_NAMES]),
    ("initial-nan", TUNING, [(KS, KS + "\ninitial = nan")], "param.2.initial"),
    ("log-lower-negative", TUNING, [(BETA, BETA.replace("0.1", "-1.0"))], [("beta", "param.5")]),
    # optimiser, iterations and the other keys
    ("optimizer-unknown-name", TUNING, [('name = "adam"', 'name = "adma"')],
     ["optimizer.name", "adma"]),
    ("learning-rate-zero", TUNING, [(LR, "learning_rate = 0.0 ")], "optimizer.learning_rate"),
    ("learning-rate-negative", TUNING, [(LR, "learning_rate = -0.1 ")],
     "optimizer.learning_rate"),
    ("iterations-quoted", TUNING, [("iterations = 40", 'iterations = "40"')], "iterations"),
    ("gradient-unknown", TUNING, [('gradient = "reverse"', 'gradient = "backward"')], "gradient"),
    ("rtol-negative", TUNING, [("rtol = 1e-4", "rtol = -1e-4")], "rtol"),
    ("checkpoints-zero", TUNING, [("rtol = 1e-4", "rtol = 1e-4\ncheckpoints = 0")], "checkpoints"),
    ("objective-all-zero", TUNING, [("rmse = 1.0\nenergy = 1.0", "rmse = 0.0\nenergy = 0.0")],
     "objective"),
    ("aggregate-unknown", TUNING, [("normalise = true", 'normalise = true\naggregate = "median"')],
     "objective.aggregate"),
    # the base and its settings
    ("base-missing", TUNING, [("arm_rise.toml", "arm_rise_typo.toml")],
     ["base", "arm_rise_typo.toml"]),
    ("spec-set-bad-value", TUNING, [("sim.t1=10.0", "sim.t1=-10.0")], "sim.t1"),
]

# (id, edits, names): refused at once, before the rollout compiles.
TUNE_AT_ONCE = [
    ("lower-equals-upper", [(KS, KS.replace("1.0", "210.0").replace("2000.0", "210.0"))],
     [KS_NAMES]),
    ("initial-above-upper", [(KS, KS + "\ninitial = 5000.0")], [KS_NAMES]),
    ("base-value-below-lower", [(KS, KS.replace("1.0", "300.0"))], [KS_NAMES]),
]

TUNE_OVERRIDES = ("unknown-key-in-table", "R-not-positive-definite", "kc-nan",
                  "set-without-equals")
# fmt: on


def tune(id, source=TUNING, edits=(), names=(), extra=(), **kwargs) -> Case:
    files = {"spec.toml": Derived(source, tuple(edits))}
    args = ["tune", "{tmp}/spec.toml", "--out", "{out}", *extra]
    return case(id, args, names, files, **kwargs)


TUNE = [
    *[tune(*spec) for spec in TUNE_SPECS],
    *[tune(id, TUNING, edits, names, fast=True) for id, edits, names in TUNE_AT_ONCE],
    tune("set-grid-beyond-memory", names=[GRID_KEYS], extra=["--set", "sim.t1=1e6"], fast=True),
    *[
        tune(f"set-{id}", names=key, extra=sets(overrides))
        for id, _, overrides, key, _ in BAD_OVERRIDES
        if id in TUNE_OVERRIDES
    ],
    tune(
        "base-extends-missing-parent",
        edits=[(TUNING_BASE, 'base = "{bad}"')],
        names=["base", "{bad_key}"],
        bad="extends-missing-parent",
    ),
    tune(
        "base-extends-a-number",
        edits=[(TUNING_BASE, 'base = "{bad}"')],
        names=["base", "{bad_key}"],
        bad="extends-not-a-string",
    ),
    case(
        "param-list-empty",
        ["tune", "{tmp}/spec.toml", "--out", "{out}"],
        "param",
        {"spec.toml": 'name = "empty"\nbase = "{arm}"\nparam = []\n[objective]\nrmse = 1.0\n'},
    ),
    tune(
        "iterations-option-negative", names="--iterations", extra=["--iterations", "-1"], usage=True
    ),
    tune(
        "iterations-option-a-word", names="--iterations", extra=["--iterations", "ten"], usage=True
    ),
    case("spec-missing", ["tune", "{tmp}/missing.toml", "--out", "{out}"], "SPEC", usage=True),
    case(
        "spec-not-toml",
        ["tune", "{tmp}/spec.toml", "--out", "{out}"],
        "spec.toml",
        {"spec.toml": "[objective\n"},
    ),
    case(
        "spec-not-utf8",
        ["tune", "{tmp}/spec.toml", "--out", "{out}"],
        "spec.toml",
        {"spec.toml": LATIN1},
    ),
]


# --- OUT: --out under a plain file, in a read-only directory, or a plain file -------------

# Valid inputs of each command that writes, so that only --out is at fault.
VALID = {
    "run": (["run", ARM, "--quiet", "--no-figures"], {}),
    "sweep": (["sweep", NDO_SCALE], {}),
    "tune": (["tune", "{tmp}/spec.toml"], {"spec.toml": Derived(TUNING)}),
    "merge": (["merge", "{tmp}/a"], {"a": FakeSweep()}),
    "plot": (["plot", "{tmp}/results/results.nc"], {"results": FakeResults()}),
    "reproduce": (["reproduce", "--configs", CONFIGS, "--quiet"], {}),
}
OUT_PLACES = [
    ("under-a-plain-file", "{file}/out", [("--out", "{file}")], False),
    ("in-a-read-only-directory", "{ro}/out", [("--out", "{ro}")], False),
    ("a-plain-file", "{file}", [("--out", "{file}")], False),
]

OUT = [
    case(f"{command}-{where}", [*args, "--out", out], names, files, usage=usage)
    for command, (args, files) in VALID.items()
    for where, out, names, usage in OUT_PLACES
]


# --- PROCESS: the real interpreter --------------------------------------------------------

PROCESS = [
    case(
        "run-grid-beyond-indexing",
        ["run", ARM, "--set", "sim.t1=1e308", "--out", "{out}"],
        [GRID_KEYS],
    ),
    sweep("sweep-shard-letters", NDO_SCALE, [], "--shard", ["--shard", "a/b"]),
    merge("merge-sweep-json-truncated", ["a"], "a/sweep.json", {"a": FakeSweep(manifest='{"fi')}),
    plot("plot-plain-text", "results.nc", "results.nc", {"results.nc": "not a dataset\n"}),
    # a plugin named like a library that this process has not imported yet
    case(
        "plugin-named-like-zarr",
        ["run", "{tmp}/child.toml", "--set", "sim.t1=0.05", "--no-figures", "--out", "{out}"],
        ["plugins.0", "zarr"],
        {
            "child.toml": 'extends = "{arm}"\nplugins = ["zarr.py"]\n',
            "zarr.py": "# a plugin whose name is zarr's\n",
        },
    ),
]


# --- writing a case's inputs --------------------------------------------------------------


def _substitute(text: str, values: dict) -> str:
    for key, value in values.items():
        text = text.replace("{" + key + "}", value)
    return text


def _derived(spec: Derived, values: dict) -> str:
    text = spec.source.read_text()
    for old, new in spec.edits:
        assert old in text, f"{spec.source.name} no longer holds {old!r}: update the case"
        text = text.replace(old, _substitute(new, values), 1)
    # The shipped specs name their bases relative to themselves; the copy lies elsewhere.
    return re.sub(
        r'"(\.\./[^"]+)"',
        lambda m: json.dumps((spec.source.parent / m[1]).resolve().as_posix()),
        text,
    )


def _fake_spec(values) -> str:
    """The spec of a FakeSweep: the RISE arm over `controller.ks`, one variant per block."""
    return (
        f'name = "fake"\nbase = "{ARM.as_posix()}"\nset = ["sim.t1=0.2"]\nchunk_size = 1\n'
        f'[[axis]]\npath = "controller.ks"\nvalues = {list(values)}\n'
    )


def _damage(path: Path, kind: str) -> None:
    """Damage the finished sweep directory `path` as `kind` says."""
    store = path / "results.zarr"
    if kind == "store-missing":
        shutil.rmtree(store)
    elif kind == "store-metadata-not-json":
        (store / "zarr.json").write_bytes(b'{"zarr_format": 3, "attri')
    elif kind == "store-metadata-without-attributes":
        metadata = json.loads((store / "zarr.json").read_text())
        del metadata["attributes"]
        (store / "zarr.json").write_text(json.dumps(metadata))
    elif kind == "store-of-another-sweep":
        # The store of a sweep over other values, under this one's sweep.json.
        other = path.with_name(path.name + ".other")
        fake_sweep_dir(other, spec=_fake_spec((1.0, 2.0)))
        shutil.rmtree(store)
        shutil.move(other / "results.zarr", store)
        shutil.rmtree(other)
        other.with_name(other.name + ".toml").unlink()
    elif kind == "chunk-not-zarr":
        # The first block's rmse: one chunk file of the store, overwritten.
        chunk = store / "rmse" / "c" / "0"
        assert chunk.is_file(), sorted(p.name for p in chunk.parent.iterdir())
        chunk.write_bytes(b"not a zarr chunk\n")
    elif kind == "marker-missing":
        (path / "done" / "block_000001.json").unlink()
    else:
        raise KeyError(kind)


DAMAGES = (
    "store-missing",
    "store-metadata-not-json",
    "store-metadata-without-attributes",
    "store-of-another-sweep",
    "chunk-not-zarr",
    "marker-missing",
)


def _fake_sweep(path: Path, spec: FakeSweep) -> None:
    fake_sweep_dir(path, spec.manifest, spec=_fake_spec(spec.values))
    if not spec.with_manifest:
        (path / "sweep.json").unlink()
    if spec.damage is not None:
        assert spec.damage in DAMAGES, spec.damage
        _damage(path, spec.damage)


def _exported(path: Path) -> Path:
    """`path`, the netCDF file that `robust-adp export` writes from a FakeSweep (whose
    directory is removed afterwards)."""
    from robust_adp.app.sweep import export

    source = path.with_name(path.name + ".sweep")
    _fake_sweep(source, FakeSweep())
    export(source, path)
    shutil.rmtree(source)
    source.with_name(source.name + ".toml").unlink()
    return path


def _not_results(path: Path, kind: str) -> None:
    import xarray as xr

    if kind == "netcdf":
        xr.Dataset({"x": ("i", [1.0, 2.0])}).to_netcdf(path, engine="h5netcdf")
        return
    real = _exported(path.with_name(path.name + ".real"))
    if kind == "truncated":
        path.write_bytes(real.read_bytes()[:600])
    elif kind == "wrong-axis":
        dataset = xr.load_dataset(real, engine="h5netcdf")
        assert json.loads(dataset.attrs["grid_axes"]) == ["ks"]
        dataset.attrs["grid_axes"] = '["gamma1"]'
        dataset.to_netcdf(path, engine="h5netcdf")
    elif kind == "axis-dropped":
        dataset = xr.load_dataset(real, engine="h5netcdf")
        dataset.isel(ks=0).to_netcdf(path, engine="h5netcdf")
    else:
        raise KeyError(kind)
    real.unlink()


def _write(path: Path, content, values: dict) -> None:
    if isinstance(content, bytes):
        path.write_bytes(content)
    elif isinstance(content, str):
        path.write_text(_substitute(content, values))
    elif isinstance(content, Symlink):
        path.symlink_to(content.target)
    elif isinstance(content, Directory):
        path.mkdir()
    elif isinstance(content, Fifo):
        os.mkfifo(path)
    elif isinstance(content, Sparse):
        with open(path, "wb") as file:
            file.truncate(content.size)
    elif isinstance(content, ExtendsChain):
        path.mkdir()
        for k in range(content.length):
            parent = f"{k + 1}.toml" if k + 1 < content.length else values["arm"]
            (path / f"{k}.toml").write_text(f"extends = {json.dumps(parent)}\n")
    elif isinstance(content, RunDirectory):
        path.mkdir()
        (path / "config.toml").write_text('extends = "arm_rise.toml"\n')
        (path / "metrics.json").write_text('{"status": "ok"}\n')
        (path / "trajectory.nc").write_bytes(b"a trajectory")
    elif isinstance(content, Derived):
        path.write_text(_derived(content, values))
    elif isinstance(content, FakeSweep):
        _fake_sweep(path, content)
    elif isinstance(content, FakeResults):
        path.mkdir()
        _exported(path / "results.nc")
    elif isinstance(content, NotResults):
        _not_results(path, content.kind)
    elif isinstance(content, ShippedConfigs):
        path.mkdir()
        for shipped in CONFIGS.glob("*.toml"):
            shutil.copy(shipped, path / shipped.name)
        for name, text in content.changes:
            if text is None:
                (path / name).unlink()
            else:
                (path / name).write_text(text)
    else:
        raise TypeError(content)


def _make_read_only(directory: Path) -> bool:
    """Make `directory` unwritable, for root too (which ignores permission bits but not the
    immutable attribute). False where that cannot be done."""
    directory.chmod(0o555)
    if os.geteuid() != 0:
        return True
    try:
        return subprocess.run(["chattr", "+i", directory], capture_output=True).returncode == 0
    except OSError:
        return False


def _make_writable(directory: Path) -> None:
    if os.geteuid() == 0:
        subprocess.run(["chattr", "-i", directory], capture_output=True)
    directory.chmod(0o755)


def snapshot(root: Path) -> set[str]:
    """Every path under `root` (files, directories, links), relative to it."""
    paths = set()
    for folder, directories, files in os.walk(root):
        for name in directories + files:
            paths.add(os.path.relpath(os.path.join(folder, name), root))
    return paths


# The case's directory, in the names an error must give and in the error itself: its path
# holds the case's id (`test_run_file_extends_empty_st0`), which must not count as naming.
TMP = "<tmp>"


def prepare(case: Case, directory: Path) -> tuple[list[str], tuple, Path | None]:
    """Write the case's inputs under `directory`; returns its arguments, the names its error
    must give (the directory written TMP), and the read-only directory to make writable again
    afterwards (if any)."""
    values = {
        "tmp": str(directory),
        "out": str(directory / "out"),
        "file": str(directory / "plain-file"),
        "ro": str(directory / "read-only"),
        "arm": ARM.as_posix(),
    }
    if case.bad is not None:
        (directory / "bad").mkdir()
        bad, key = write_bad_file(case.bad, directory / "bad")
        values.update(bad=bad.as_posix(), bad_key=str(key))
    for name, content in case.files:
        _write(directory / name, content, values)
    text = " ".join(case.args)
    if "{file}" in text:
        (directory / "plain-file").write_text("a plain file, not a directory\n")
    read_only = None
    if "{ro}" in text:
        read_only = directory / "read-only"
        read_only.mkdir()
        if not _make_read_only(read_only):
            _make_writable(read_only)
            pytest.skip("no way to make a directory read-only here (root without chattr)")
    args = [_substitute(arg, values) for arg in case.args]

    def named(name: str) -> str:
        return _substitute(name, values).replace(str(directory), TMP)

    names = tuple(
        named(name) if isinstance(name, str) else tuple(map(named, name)) for name in case.names
    )
    return args, names, read_only


# --- the checks ---------------------------------------------------------------------------


def assert_names(text: str, names) -> None:
    for name in names:
        alternatives = (name,) if isinstance(name, str) else name
        assert any(a in text for a in alternatives), f"{text!r} names none of {alternatives}"


def assert_error_output(stderr: str, names, usage: bool, directory: Path) -> None:
    """One `error: ` line naming `names`; or, with `usage`, click's block (`Usage: ...` then
    `Error: ...`, or that line alone) naming them from its `Error:` line on."""
    lines = stderr.replace(str(directory), TMP).splitlines()
    if usage:
        errors = [i for i, line in enumerate(lines) if line.startswith("Error: ")]
        assert errors and all(
            line.startswith(("Usage: ", "Try ")) or not line for line in lines[: errors[0]]
        ), f"want click's usage block on stderr, got {stderr!r}"
        assert_names("\n".join(lines[errors[0] :]), names)
    else:
        assert len(lines) == 1 and lines[0].startswith("error: "), (
            f"want one 'error: ' line on stderr, got {stderr!r}"
        )
        assert_names(lines[0], names)


@pytest.fixture(autouse=True)
def nothing_simulates(monkeypatch):
    """Building a time grid or calling `diffeqsolve` means the bad input got past every check:
    fail at once. Also keep `robust-adp sweep` in this process, which it leaves (`os.execv`)
    unless XLA_FLAGS sets the host device count."""

    def refuse(*args, **kwargs):
        raise AssertionError("reached the simulation: the input must be refused before tracing")

    monkeypatch.setattr(robust_adp.engine._simulate, "time_grid", refuse)
    monkeypatch.setattr(dfx, "diffeqsolve", refuse)
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" not in flags:
        monkeypatch.setenv("XLA_FLAGS", f"{flags} --xla_force_host_platform_device_count=2")

    def restart(*args):
        raise AssertionError("the command restarted the interpreter")

    monkeypatch.setattr(os, "execv", restart)


def check(case: Case, tmp_path: Path) -> None:
    args, names, read_only = prepare(case, tmp_path)
    before = snapshot(tmp_path)
    try:
        began = time.perf_counter()
        result = invoke(args)
        seconds = time.perf_counter() - began
    finally:
        if read_only is not None:
            _make_writable(read_only)
    command = f"robust-adp {' '.join(args)}"
    assert "Traceback" not in result.output, f"{command}\n{result.output}"
    assert result.exit_code == 2, (
        f"{command}: exit {result.exit_code}, {result.exception!r}\n{result.output}"
    )
    assert isinstance(result.exception, SystemExit), result.exc_info
    assert_error_output(result.stderr, names, case.usage, tmp_path)
    assert snapshot(tmp_path) == before, f"wrote {sorted(snapshot(tmp_path) - before)}"
    if case.fast:
        assert seconds < FAST_S, f"took {seconds:.1f} s: the input must be refused at once"


@pytest.mark.parametrize("case", params(RUN))
def test_run(case, tmp_path):
    check(case, tmp_path)


@pytest.mark.parametrize("case", params(KINDS))
def test_kinds(case, tmp_path):
    check(case, tmp_path)


@pytest.mark.parametrize("case", params(REPRODUCE))
def test_reproduce(case, tmp_path):
    check(case, tmp_path)


@pytest.mark.parametrize("case", params(SWEEP))
def test_sweep(case, tmp_path):
    check(case, tmp_path)
    assert not (tmp_path / "out" / "sweep.json").exists()
    assert not (tmp_path / "out" / "results.zarr").exists()


@pytest.mark.parametrize("case", params(MERGE))
def test_merge(case, tmp_path):
    check(case, tmp_path)


@pytest.mark.parametrize("case", params(PLOT))
def test_plot(case, tmp_path):
    check(case, tmp_path)


@pytest.mark.parametrize("case", params(EXPORT))
def test_export(case, tmp_path):
    check(case, tmp_path)
    assert not (tmp_path / "export.nc").exists()


@pytest.mark.parametrize("case", params(TUNE))
def test_tune(case, tmp_path):
    check(case, tmp_path)


@pytest.mark.parametrize("case", params(OUT))
def test_out(case, tmp_path):
    check(case, tmp_path)


@pytest.fixture(scope="module")
def processes(tmp_path_factory):
    """Every PROCESS case started at once (each interpreter takes seconds to import JAX):
    by id, the process, its directory, the names its error must give, and what was there."""
    started = {}
    for item in PROCESS:
        directory = tmp_path_factory.mktemp(item.id)
        args, names, _ = prepare(item, directory)
        before = snapshot(directory)
        process = subprocess.Popen(
            [sys.executable, "-m", "robust_adp.app.cli", *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            cwd=directory,
            env={**os.environ, "ROBUST_ADP_CACHE": ""},
        )
        started[item.id] = (process, directory, names, before)
    yield started
    for process, *_ in started.values():
        if process.poll() is None:
            process.kill()
            process.wait()


@pytest.mark.parametrize("case", params(PROCESS))
def test_real_process(case, processes):
    """`python -m robust_adp.app.cli`: the interpreter's exit status and stderr, nothing written."""
    process, directory, names, before = processes[case.id]
    stdout, stderr = process.communicate(timeout=120)
    assert "Traceback" not in stdout + stderr, stderr
    assert process.returncode == 2, (process.returncode, stderr)
    assert_error_output(stderr, names, case.usage, directory)
    assert snapshot(directory) == before, f"wrote {sorted(snapshot(directory) - before)}"
