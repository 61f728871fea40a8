"""The report of the Table 3.1 maps (`tools/table31_maps.py`): the relative errors against the
thesis, the distances it ranks variants by, and the learned weights' gap to the printed ones,
on a hand-built results dataset whose answers follow from Table 3.1's printed values."""

import importlib.util
import sys

import numpy as np
import pytest
import xarray as xr

from robust_adp.app._thesis import TABLE_3_1

from .conftest import ROOT

_spec = importlib.util.spec_from_file_location("_table31_maps", ROOT / "tools" / "table31_maps.py")
report = sys.modules.setdefault("_table31_maps", importlib.util.module_from_spec(_spec))
_spec.loader.exec_module(report)

BASES = ["rise", "tv_rise"]


def _dataset(factors, weights_shift=0.0, status=("ok", "ok")):
    """Two variants (dimension `k`) per base: the first at the thesis's values exactly, the
    second with each of RMSE, E_T and CE critic multiplied by `factors[key]`."""

    def column(key):
        printed = np.array([TABLE_3_1[b][report.THESIS_KEY[key]] for b in BASES])
        return (("base", "k"), np.stack([printed, printed * factors.get(key, 1.0)], axis=1))

    weights = np.array([TABLE_3_1[b]["weights"] for b in BASES])[:, None, :] + weights_shift
    return xr.Dataset(
        {
            **{k: column(k) for k in report.THESIS_KEY},
            "status": (("base", "k"), np.array([["ok", status[0]], ["ok", status[1]]])),
            "final_critic_weights": (("base", "k", "weight"), np.repeat(weights, 2, axis=1)),
        },
        coords={"base": BASES, "k": [1.0, 2.0]},
    )


def test_relative_errors_and_distances_against_the_printed_values():
    ds = _dataset({"rmse": 1.1, "energy": 0.98, "critic_weight_error": 3.0})
    errors = report.relative_errors(ds)
    np.testing.assert_allclose(errors["rmse"].values, [[0.0, 0.1]] * 2, atol=1e-12)
    np.testing.assert_allclose(errors["energy"].values, [[0.0, -0.02]] * 2, atol=1e-12)
    np.testing.assert_allclose(errors["critic_weight_error"].values, [[0.0, 2.0]] * 2, atol=1e-12)
    # One column: sqrt((0.1^2 + 0.02^2 + 2^2) / 3); both columns alike here.
    expected = np.sqrt((0.01 + 0.0004 + 4.0) / 3)
    np.testing.assert_allclose(report.distance(ds).values, [[0.0, expected]] * 2, atol=1e-12)
    np.testing.assert_allclose(report.joint_distance(ds).values, [0.0, expected], atol=1e-12)


def test_the_joint_distance_needs_both_columns_ok_and_weighs_them_alike():
    # Only TV-RISE's RMSE off by 30 %: the six-number RMS is sqrt(0.09 / 6).
    ds = _dataset({})
    ds["rmse"].loc[{"base": "tv_rise", "k": 2.0}] *= 1.3
    assert float(report.joint_distance(ds).sel(k=2.0)) == pytest.approx(np.sqrt(0.09 / 6))
    failed = _dataset({}, status=("ok", "step_limit"))
    assert np.isnan(float(report.joint_distance(failed).sel(k=2.0)))
    assert float(report.joint_distance(failed).sel(k=1.0)) == 0.0


def test_the_weights_gap_is_to_the_weights_the_table_prints():
    """Each of the eight learned weights 0.01 off the printed ones: a gap of sqrt(8) 0.01,
    whatever CE says."""
    ds = _dataset({}, weights_shift=0.01)
    np.testing.assert_allclose(report.weights_gap(ds).values, np.sqrt(8) * 0.01, rtol=1e-12)
