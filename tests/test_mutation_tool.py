"""`tools/mutate.py`'s handling of a mutation list: selections taken from the module's test
files where an entry names none (as in a list written blind), the module map covering the
package, and the record of which list was run."""

import hashlib
import importlib.util
import sys

import pytest

from .conftest import ROOT

_spec = importlib.util.spec_from_file_location("_mutate_tool", ROOT / "tools" / "mutate.py")
mutate = sys.modules.setdefault("_mutate_tool", importlib.util.module_from_spec(_spec))
_spec.loader.exec_module(mutate)  # registered first: its dataclasses look their module up

ENTRY = """
[[mutation]]
id = "{id}"
file = "{file}"
description = "a slip"
original = "x"
replacement = "y"
"""


def test_every_module_of_the_package_has_test_files_in_the_map():
    selections = mutate.load_selections({}, mutate.DEFAULT_SELECTIONS)
    assert mutate.unmapped_modules(ROOT, selections) == []
    for key, selection in selections.items():
        kept, dropped = mutate.present_selection(ROOT, selection)
        assert kept and not dropped, key


def test_an_entry_without_a_selection_runs_the_test_files_of_its_module(tmp_path):
    path = tmp_path / "blind.toml"
    path.write_text(
        ENTRY.format(id="exact", file="robust_adp/app/sweep/_store.py")
        + ENTRY.format(id="pattern", file="robust_adp/app/sweep/_summary.py")
        + ENTRY.format(id="own", file="robust_adp/metrics.py")
        + 'selection = ["tests/test_metrics.py", "-k", "energy"]\n'
    )
    by_id = {m.id: m.selection for m in mutate.load_mutations(path)}
    assert by_id == {
        "exact": ["tests/test_sweep_store.py", "tests/test_markers.py", "tests/test_sweep.py"],
        "pattern": ["tests/test_sweep.py", "tests/test_sweep_store.py"],
        "own": ["tests/test_metrics.py", "-k", "energy"],
    }


def test_a_lists_own_selections_table_replaces_the_map(tmp_path):
    path = tmp_path / "blind.toml"
    path.write_text(
        '[selections]\n"robust_adp/app/sweep/*.py" = "tests/test_sweep.py -k store"\n'
        + ENTRY.format(id="store", file="robust_adp/app/sweep/_store.py")
        + ENTRY.format(id="unmapped", file="robust_adp/metrics.py")
    )
    with pytest.raises(ValueError, match="mutation unmapped: no selection, and no"):
        mutate.load_mutations(path)
    path.write_text(path.read_text().rsplit("[[mutation]]", 1)[0])
    (store,) = mutate.load_mutations(path)
    assert store.selection == ["tests/test_sweep.py", "-k", "store"]


def test_the_report_names_the_list_by_its_digest(tmp_path):
    path = tmp_path / "blind.toml"
    path.write_text(ENTRY.format(id="a", file="robust_adp/metrics.py"))
    record = mutate.list_provenance(path)
    assert record["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()
    assert record["commit"] is None  # not in this repository
    assert {m.id for m in mutate.load_mutations(mutate.DEFAULT_LIST)} >= {"mc_seed_ignored"}
