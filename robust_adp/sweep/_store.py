"""One zarr store of a sweep's results, filled block by block by any number of writers.

`OUT/results.zarr` is laid out whole before any block runs: every variable at its full
shape, chunked so that one block of the grid is exactly one zarr chunk of every variable
(`_grid.SweepGrid.block`, one base at a time), with its fill value (NaN, 0, "") and its
attributes, and the coordinates written. Each block is then a region write that touches
only its own chunk files, so writers in other processes or on other hosts never write the
same file. A block counts as done once its marker `OUT/done/block_NNNNNN.json` exists: it is
written atomically after the region write (the chunk files synced first), and holds the
block's region and a summary. The store holds numbers and UTF-8 strings only (no pickle).
"""

import json
import os
import shutil
from pathlib import Path

import numpy as np

from .._atomic import _fsync, temporary_path, write_text
from ._spec import SpecError

STORE = "results.zarr"
MARKERS = "done"


def store_path(out_dir: Path) -> Path:
    return Path(out_dir) / STORE


def marker_path(out_dir: Path, number: int) -> Path:
    return Path(out_dir) / MARKERS / f"block_{number:06d}.json"


def fill_value(dtype) -> object:
    """What an unwritten entry reads as: NaN, 0 or the empty string."""
    dtype = np.dtype(dtype)
    if dtype.kind == "f":
        return np.nan
    if dtype.kind in "OUT":
        return ""
    return dtype.type(0)


def stored_dtype(dtype) -> np.dtype:
    """The type a variable of `dtype` is stored as: strings as UTF-8 of any length (NumPy's
    variable-width strings, which zarr writes without reading the arrays first)."""
    dtype = np.dtype(dtype)
    return np.dtypes.StringDType() if dtype.kind in "OUT" else dtype


def template(proto, sizes: dict[str, int], chunks: dict[str, int], coords: dict, attrs: dict):
    """The lazily filled dataset of the whole store: each variable of `proto` (a block's
    dataset, any region) at the full `sizes` of its dimensions (the sizes of `proto` for
    those not in `sizes`), in chunks of `chunks` (whole along the others), filled with its
    `fill_value`; with `coords` and `attrs`."""
    import dask.array as da
    import xarray as xr

    data = {}
    for name, variable in proto.data_vars.items():
        dims = variable.dims
        shape = tuple(sizes.get(d, proto.sizes[d]) for d in dims)
        blocks = tuple(chunks.get(d, shape[k]) for k, d in enumerate(dims))
        values = da.full(
            shape, fill_value(variable.dtype), dtype=stored_dtype(variable.dtype), chunks=blocks
        )
        data[name] = (dims, values, dict(variable.attrs))
    return xr.Dataset(data, coords=coords, attrs=attrs)


def create(out_dir: Path, layout) -> bool:
    """Write the store `layout` (a `template`) as `OUT/results.zarr` unless one is there; True
    if this call created it. The store is built beside its final path and renamed into place,
    which fails where another writer has put one there first: then that one is kept."""
    final = store_path(out_dir)
    if final.exists():
        return False
    tmp = temporary_path(final)
    # The layout's lazy arrays are never computed: an unwritten entry reads as the zarr array's
    # fill value, set here.
    encoding = {
        name: {"chunks": variable.data.chunksize, "fill_value": fill_value(variable.dtype)}
        for name, variable in layout.data_vars.items()
        if hasattr(variable.data, "chunksize")
    }
    try:
        layout.to_zarr(
            tmp, mode="w", compute=False, consolidated=False, zarr_format=3, encoding=encoding
        )
        _fsync_tree(tmp)
        try:
            os.rename(tmp, final)
        except OSError:
            if final.is_dir():
                return False
            raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    _fsync(final.parent)
    return True


def _fsync_tree(root: Path) -> None:
    for directory, _, files in os.walk(root):
        for name in files:
            _fsync(Path(directory) / name)
        _fsync(Path(directory))


def read_attributes(out_dir: Path) -> dict:
    """The global attributes of `OUT/results.zarr` (its `zarr.json`), `SpecError` (one line)
    where it is not a readable store."""
    path = store_path(out_dir) / "zarr.json"
    if not path.exists():
        raise SpecError(f"{out_dir}: no {STORE} (not the directory of a sweep's store)")
    try:
        metadata = json.loads(path.read_text())
        attributes = metadata["attributes"]
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError) as error:
        raise SpecError(f"{path}: not a sweep's store ({error})") from None
    if not isinstance(attributes, dict):
        raise SpecError(f"{path}: not a sweep's store (no attributes)")
    return attributes


def write_block(out_dir: Path, dataset, region: dict[str, slice], marker: dict) -> None:
    """Write `dataset` (a block's variables, over `region` of the store's dimensions) into
    its region of the store, sync its chunk files, then write its marker (`marker` as JSON,
    with the region)."""
    import xarray as xr

    store = store_path(out_dir)
    stored = xr.open_zarr(store, consolidated=False, zarr_format=3)
    dataset = dataset.drop_vars(list(dataset.coords)).drop_attrs()
    dataset = dataset.astype({name: stored[name].dtype for name in dataset.data_vars})
    dataset.to_zarr(store, region=region, consolidated=False, zarr_format=3)
    for name in dataset.data_vars:
        chunk = [region[d].start // stored[name].encoding["chunks"][k] if d in region else 0
                 for k, d in enumerate(stored[name].dims)]  # fmt: skip
        path = store / name / "c" / "/".join(map(str, chunk))
        if path.exists():
            _fsync(path)
    record = marker | {"region": {d: [s.start, s.stop] for d, s in region.items()}}
    path = marker_path(out_dir, marker["number"])
    path.parent.mkdir(exist_ok=True)
    write_text(path, json.dumps(record) + "\n")


def done(out_dir: Path) -> dict[int, dict]:
    """The markers of the finished blocks, by block number (an unreadable marker is not
    done: its block is rerun)."""
    out = {}
    for path in sorted((Path(out_dir) / MARKERS).glob("block_*.json")):
        try:
            record = json.loads(path.read_text())
            out[int(record["number"])] = record
        except (OSError, ValueError, KeyError, TypeError):
            continue
    return out


def open_results(out_dir: Path):
    """The store's dataset, loaded, its strings as Python strings (object arrays, as the
    engine and netCDF give them; zarr reads them as NumPy's variable-width strings).
    `SpecError` (one line, naming the variable) where a chunk file does not decode."""
    import xarray as xr

    store = store_path(out_dir)
    with xr.open_zarr(store, consolidated=False, zarr_format=3) as dataset:
        for name, variable in dataset.variables.items():
            try:
                variable.load()
            except Exception as error:  # zarr's codecs raise what their libraries raise
                text = str(error).strip()
                reason = text.splitlines()[0] if text else type(error).__name__
                raise SpecError(f"{store / name}: a chunk does not decode ({reason})") from None
        return python_strings(dataset.load())


def python_strings(dataset):
    """`dataset` with its variables of NumPy's variable-width string type as object arrays."""
    for name, variable in list(dataset.variables.items()):
        if variable.dtype.kind == "T":
            dataset[name] = variable.astype(object)
    return dataset


def update_attributes(out_dir: Path, attrs: dict) -> None:
    """Add `attrs` to the store's global attributes (its `zarr.json` is replaced whole)."""
    import zarr

    group = zarr.open_group(store_path(out_dir), mode="r+", zarr_format=3)
    group.attrs.update(attrs)
