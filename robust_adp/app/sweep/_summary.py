"""Summary statistics of a sweep's grid-shaped results: counts per status, per base
statistics of each metric, and the paired comparison of two bases."""

import numpy as np

from ._results import SCALAR_METRICS, STATUS


def base_labels(dataset) -> list[str]:
    """The labels of the bases (`["base"]` for results without a `base` dimension)."""
    if "base" in dataset.dims:
        return [str(label) for label in dataset["base"].values]
    return ["base"]


def of_base(dataset, label: str):
    """The results of base `label` (all of them without a `base` dimension)."""
    return dataset.sel(base=label) if "base" in dataset.dims else dataset


def summarise(dataset) -> dict:
    """Counts per status, and per base statistics of each metric over the `ok` variants."""
    status = dataset["status"].values.astype(str)
    out = {"status": {s: int(np.sum(status == s)) for s in STATUS if np.any(status == s)}}
    labels = base_labels(dataset)
    for label in labels:
        part = of_base(dataset, label)
        ok = part["status"].values.astype(str) == "ok"
        stats = {}
        for key in SCALAR_METRICS:
            if key in part:
                values = part[key].values[ok]
                values = values[np.isfinite(values)]
                if values.size:
                    stats[key] = {
                        "mean": float(values.mean()),
                        "std": float(values.std()),
                        "min": float(values.min()),
                        "max": float(values.max()),
                    }
        out[label] = stats
    if len(labels) == 2:
        out["paired"] = paired_comparison(dataset, *labels)
    return out


def paired_comparison(dataset, first: str, second: str) -> dict:
    """Fraction of paired variants (the same point of the grid) where `second` has the
    smaller metric, over the pairs where both are `ok`."""
    a, b = of_base(dataset, first), of_base(dataset, second)
    both = (a["status"].values.astype(str) == "ok") & (b["status"].values.astype(str) == "ok")
    out = {"pairs": int(both.sum()), "first": first, "second": second}
    for key in SCALAR_METRICS:
        if key in dataset:
            wins = b[key].values[both] < a[key].values[both]
            out[f"fraction_{second}_lower_{key}"] = float(wins.mean()) if both.any() else None
    return out
