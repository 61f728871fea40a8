"""One zarr store of a sweep's results, filled block by block by any number of writers.

`OUT/results.zarr` is laid out whole before any block runs: every variable at its full
shape, chunked so that one block of the grid is exactly one zarr chunk of every variable
(`_grid.SweepGrid.block`, one base at a time), with its fill value (NaN, 0, "") and its
attributes, and the coordinates written. Each block is then a region write that touches
only its own chunk files, so writers in other processes or on other hosts never write the
same file. A block counts as done once its marker `OUT/done/block_NNNNNN.json` exists: it is
written atomically after the region write (the chunk files synced first), and holds the
block's region and a summary. The store holds numbers and UTF-8 strings only (no pickle).

What is read back is data, checked before use: the store's blocks are those its `status`
variable's shape and chunks make, which its `num_blocks` attribute must equal (`BlockGrid`);
a marker counts only where its file name, number, region and variant count are those of a
block of that grid (`done`), so a stray, duplicated, forged or out-of-range marker marks no
block done and the sweep is finished only once every block 0..N-1 has its marker. A write the
disk refuses is raised as `_atomic.WriteFailed` (one line).
"""

import dataclasses
import json
import math
import os
import re
import shutil
from pathlib import Path

import numpy as np

from ...engine import NotARegularFile, read_regular_file
from ...sweep import MAX_VARIANTS
from .._atomic import (
    fsync,
    fsync_tree,
    held_interrupt,
    reporting_write_errors,
    temporary_path,
    write_text,
)
from ._spec import SpecError

STORE = "results.zarr"
MARKERS = "done"
_MARKER_NAME = re.compile(r"block_(\d{6,})\.json")
# Beyond any metadata or marker a sweep writes (the attributes hold the spec and its bases).
_METADATA_BYTES = 256 * 2**20
_MARKER_BYTES = 2**20
# Bases of one store: beyond any sweep's, so that a forged shape is refused, not allocated.
_MAX_BASES = 10**4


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
        with reporting_write_errors(final, {str(tmp): str(final)}):
            layout.to_zarr(
                tmp, mode="w", compute=False, consolidated=False, zarr_format=3, encoding=encoding
            )
            fsync_tree(tmp)
            try:
                os.rename(tmp, final)
            except OSError:
                if final.is_dir():
                    return False
                raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    with reporting_write_errors(final):
        fsync(final.parent)
    return True


def _read_json(path: Path, limit: int):
    """The JSON value in the regular file `path` (at most `limit` bytes); `ValueError` (one
    line) where there is none."""
    try:
        return json.loads(read_regular_file(path, limit).decode())
    except (NotARegularFile, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ValueError(str(error).splitlines()[0]) from None
    except RecursionError:
        raise ValueError("nested too deeply") from None
    except OSError as error:
        raise ValueError(error.strerror or str(error)) from None


def read_attributes(out_dir: Path) -> dict:
    """The global attributes of `OUT/results.zarr` (its `zarr.json`), `SpecError` (one line)
    where it is not a readable store."""
    path = store_path(out_dir) / "zarr.json"
    if not path.exists():
        raise SpecError(f"{out_dir}: no {STORE} (not the directory of a sweep's store)")
    try:
        metadata = _read_json(path, _METADATA_BYTES)
        attributes = metadata["attributes"]
    except (ValueError, KeyError, TypeError) as error:
        raise SpecError(f"{path}: not a sweep's store ({error})") from None
    if not isinstance(attributes, dict):
        raise SpecError(f"{path}: not a sweep's store (no attributes)")
    return attributes


def _positive_integers(value, count: int | None = None) -> bool:
    return (
        isinstance(value, list)
        and (count is None or len(value) == count)
        and all(type(n) is int and n > 0 for n in value)
    )


@dataclasses.dataclass(frozen=True)
class BlockGrid:
    """The blocks of a store: its variables' dimensions `dims` (`base` first for labelled
    bases), their sizes `shape`, and `block`, the shape of one block (one zarr chunk), the
    blocks numbered in C order (base after base)."""

    dims: tuple[str, ...]
    shape: tuple[int, ...]
    block: tuple[int, ...]

    @property
    def blocks_per_dimension(self) -> tuple[int, ...]:
        return tuple(-(-n // b) for n, b in zip(self.shape, self.block, strict=True))

    @property
    def num_blocks(self) -> int:
        return math.prod(self.blocks_per_dimension)

    def region(self, number: int) -> dict[str, slice]:
        """The slice of each dimension that block `number` covers."""
        index = np.unravel_index(number, self.blocks_per_dimension)
        return {
            name: slice(int(i) * b, min((int(i) + 1) * b, n))
            for name, i, b, n in zip(self.dims, index, self.block, self.shape, strict=True)
        }

    def variants(self, number: int) -> int:
        return math.prod(s.stop - s.start for s in self.region(number).values())

    def describe(self) -> str:
        sizes = ", ".join(f"{d} {n}" for d, n in zip(self.dims, self.shape, strict=True))
        return f"{sizes} in blocks of {'x'.join(map(str, self.block))}"


def block_grid(out_dir: Path) -> BlockGrid:
    """The blocks of `OUT/results.zarr` (`BlockGrid`), from the shape, chunk shape and
    dimension names of its `status` variable, checked (as many positive integers as names,
    at most `MAX_VARIANTS` variants per base), and its attribute `num_blocks`, which must be
    the number of blocks they make. `SpecError` (one line) otherwise."""
    attributes = read_attributes(out_dir)
    store = store_path(out_dir)
    path = store / "status" / "zarr.json"
    try:
        metadata = _read_json(path, _METADATA_BYTES)
        names = metadata["dimension_names"]
        shape = metadata["shape"]
        block = metadata["chunk_grid"]["configuration"]["chunk_shape"]
    except FileNotFoundError:
        raise SpecError(f"{store}: not a sweep's store (no status)") from None
    except (ValueError, KeyError, TypeError) as error:
        raise SpecError(f"{path}: not a sweep's store ({error})") from None
    valid = (
        isinstance(names, list)
        and len(names) > 0
        and all(isinstance(n, str) for n in names)
        and _positive_integers(shape, len(names))
        and _positive_integers(block, len(names))
    )
    if not valid:
        raise SpecError(f"{path}: not a sweep's store (its shape, chunks or dimension names)")
    bases = shape[0] if names[0] == "base" else 1
    per_base = math.prod(shape) // bases
    if bases > _MAX_BASES or per_base > MAX_VARIANTS:
        raise SpecError(f"{path}: not a sweep's store (a shape of {math.prod(shape):.3g} variants)")
    grid = BlockGrid(tuple(names), tuple(shape), tuple(block))
    count = attributes.get("num_blocks")
    if type(count) is not int or count != grid.num_blocks:
        raise SpecError(
            f"{store}: num_blocks must be the {grid.num_blocks} blocks of its grid, got {count!r}"
        )
    return grid


def read_marker(path: Path, number: int, grid: BlockGrid) -> dict:
    """The record of the marker file `path`, named for block `number` of `grid`; `ValueError`
    (saying why) where it does not mark that block done: the block is not one of the grid's,
    or the file is not a JSON object whose `number`, `region` and `variants` are the block's."""
    if not 0 <= number < grid.num_blocks:
        raise ValueError(f"block {number} is not among the {grid.num_blocks} blocks of the grid")
    try:
        record = _read_json(path, _MARKER_BYTES)
    except ValueError as error:
        raise ValueError(f"unreadable ({error})") from None
    if not isinstance(record, dict):
        raise ValueError("not a JSON object")
    if type(record.get("number")) is not int or record["number"] != number:
        raise ValueError(f"its number is {record.get('number')!r}, not {number}")
    region = {d: [s.start, s.stop] for d, s in grid.region(number).items()}
    if record.get("region") != region:
        raise ValueError(f"its region is {record.get('region')!r}, not {region}")
    variants = grid.variants(number)
    if type(record.get("variants")) is not int or record["variants"] != variants:
        raise ValueError(f"its variant count is {record.get('variants')!r}, not {variants}")
    return record


def marker_files(out_dir: Path) -> dict[Path, int]:
    """The marker files in `OUT/done` (named `block_NNNNNN.json`), with the number each name
    gives."""
    try:
        entries = sorted(os.listdir(Path(out_dir) / MARKERS))
    except (FileNotFoundError, NotADirectoryError):
        return {}
    markers = {}
    for name in entries:
        match = _MARKER_NAME.fullmatch(name)
        if match is not None:
            markers[Path(out_dir) / MARKERS / name] = int(match[1])
    return markers


def write_block(out_dir: Path, dataset, region: dict[str, slice], marker: dict) -> None:
    """Write `dataset` (a block's variables, over `region` of the store's dimensions) into
    its region of the store, sync its chunk files, then write its marker (`marker` as JSON,
    with the region)."""
    store = store_path(out_dir)
    with open_store(out_dir) as stored:
        dtypes = {name: stored[name].dtype for name in dataset.data_vars}
        chunks = {name: stored[name].encoding["chunks"] for name in dataset.data_vars}
        dims = {name: stored[name].dims for name in dataset.data_vars}
    dataset = dataset.drop_vars(list(dataset.coords)).drop_attrs().astype(dtypes)
    with reporting_write_errors(store):
        dataset.to_zarr(store, region=region, consolidated=False, zarr_format=3)
        for name in dataset.data_vars:
            chunk = [region[d].start // chunks[name][k] if d in region else 0
                     for k, d in enumerate(dims[name])]  # fmt: skip
            path = store / name / "c" / "/".join(map(str, chunk))
            if path.exists():
                fsync(path)
    record = marker | {"region": {d: [s.start, s.stop] for d, s in region.items()}}
    path = marker_path(out_dir, marker["number"])
    with reporting_write_errors(path):
        path.parent.mkdir(exist_ok=True)
    write_text(path, json.dumps(record) + "\n")


def done(out_dir: Path, grid: BlockGrid | None = None) -> dict[int, dict]:
    """The markers of the finished blocks of `grid` (default: the store's, `block_grid`), by
    block number: those `read_marker` accepts. Any other marker file marks nothing (its block
    is rerun)."""
    grid = block_grid(out_dir) if grid is None else grid
    out = {}
    for path, number in marker_files(out_dir).items():
        try:
            out[number] = read_marker(path, number, grid)
        except ValueError:
            continue
    return out


def open_store(out_dir: Path):
    """The store `OUT/results.zarr` opened lazily (`xarray.open_zarr`, a context manager);
    `SpecError` (one line) where its metadata does not open (an unknown codec, say)."""
    import xarray as xr

    store = store_path(out_dir)
    try:
        return xr.open_zarr(store, consolidated=False, zarr_format=3)
    except Exception as error:  # zarr raises what its metadata parsers and registries raise
        raise SpecError(f"{store}: not a readable zarr store ({_first_line(error)})") from None


def _first_line(error: BaseException) -> str:
    text = str(error).strip()
    return text.splitlines()[0] if text else type(error).__name__


def open_results(out_dir: Path):
    """The store's dataset, loaded, its strings as Python strings (object arrays, as the
    engine and netCDF give them; zarr reads them as NumPy's variable-width strings).
    `SpecError` (one line, naming the variable) where its metadata does not open or a chunk
    file does not decode."""
    store = store_path(out_dir)
    with open_store(out_dir) as dataset:
        for name, variable in dataset.variables.items():
            try:
                variable.load()
            except Exception as error:  # zarr's codecs raise what their libraries raise
                reason = _first_line(error)
                raise SpecError(f"{store / name}: a chunk does not decode ({reason})") from None
        return python_strings(dataset.load())


def python_strings(dataset):
    """`dataset` with its variables of NumPy's variable-width string type as object arrays."""
    for name, variable in list(dataset.variables.items()):
        if variable.dtype.kind == "T":
            dataset[name] = variable.astype(object)
    return dataset


def consolidate(out_dir: Path) -> None:
    """Gather the metadata of every variable into the store's root `zarr.json` (zarr's
    consolidated metadata), so that `xr.open_zarr` reads it from one file and without its
    warning about unconsolidated metadata. Done once every block is written and the
    attributes are final: the store's metadata does not change after that. zarr replaces
    `zarr.json` whole (written beside it and renamed), with Ctrl-C held so that no
    temporary is left beside it; the file is then synced."""
    import warnings

    import zarr

    store = store_path(out_dir)
    with reporting_write_errors(store), held_interrupt(), warnings.catch_warnings():
        # Consolidated metadata is zarr-python's extension of format 3, which xarray reads.
        warnings.filterwarnings("ignore", "Consolidated metadata", UserWarning)
        zarr.consolidate_metadata(str(store), zarr_format=3)
        fsync(store / "zarr.json")
        fsync(store)


def update_attributes(out_dir: Path, attrs: dict) -> None:
    """Add `attrs` to the store's global attributes (its `zarr.json` is replaced whole)."""
    import zarr

    store = store_path(out_dir)
    with reporting_write_errors(store / "zarr.json"):
        group = zarr.open_group(store, mode="r+", zarr_format=3)
        group.attrs.update(attrs)
