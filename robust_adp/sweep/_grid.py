"""The shape of a sweep's results: one dimension per factor of the axes, and its blocks.

A block is a hyper-rectangle of the grid, of at most `chunk_size` variants: the unit that is
run as one compiled call and stored as one zarr chunk. The block shape fills the fastest
varying dimensions first, so a block is as close to a contiguous run of the variant table as
the grid allows; blocks at the grid's upper edges are smaller and run padded to the same
compiled size.
"""

import dataclasses
import math

import numpy as np

from .._axes import Dimension


def block_shape(sizes: tuple[int, ...], chunk_size: int) -> tuple[int, ...]:
    """The largest block of at most `chunk_size` variants that fills the last dimensions
    first (`(16, 16)` with 32: `(2, 16)`)."""
    shape, room = [], chunk_size
    for size in reversed(sizes):
        extent = max(1, min(size, room))
        shape.append(extent)
        room //= extent
    return tuple(reversed(shape))


@dataclasses.dataclass(frozen=True)
class SweepGrid:
    """The dimensions of one table of variants (`_axes.variants`) and its blocks.

    `values[i, j]` is parameter `j` of variant `i`, the variants in C order over
    `dimensions`; `block` the shape of one block."""

    dimensions: tuple[Dimension, ...]
    values: np.ndarray
    block: tuple[int, ...]

    @classmethod
    def of(cls, dimensions, values: np.ndarray, chunk_size: int) -> "SweepGrid":
        sizes = tuple(d.size for d in dimensions)
        return cls(tuple(dimensions), values, block_shape(sizes, chunk_size))

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(d.name for d in self.dimensions)

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(d.size for d in self.dimensions)

    @property
    def blocks_per_dimension(self) -> tuple[int, ...]:
        return tuple(-(-n // b) for n, b in zip(self.shape, self.block, strict=True))

    @property
    def num_blocks(self) -> int:
        return math.prod(self.blocks_per_dimension)

    def region(self, block: int) -> dict[str, slice]:
        """The slice of each dimension that block number `block` (C order) covers."""
        if not 0 <= block < self.num_blocks:
            raise ValueError(f"block: must be in [0, {self.num_blocks}), got {block}")
        index = np.unravel_index(block, self.blocks_per_dimension)
        return {
            name: slice(int(i) * b, min((int(i) + 1) * b, n))
            for name, i, b, n in zip(self.names, index, self.block, self.shape, strict=True)
        }

    def rows(self, block: int) -> np.ndarray:
        """The rows of `values` in block `block`, in C order over its region."""
        ranges = [np.arange(s.start, s.stop) for s in self.region(block).values()]
        grids = np.meshgrid(*ranges, indexing="ij")
        return np.ravel_multi_index(tuple(g.ravel() for g in grids), self.shape)

    def coordinates(self) -> dict[str, tuple[str, np.ndarray]]:
        """The values along each dimension, by parameter name: `{name: (dimension, values)}`
        (the draws of the samples, the members of a zip, a grid axis's values)."""
        table = self.values.reshape(*self.shape, self.values.shape[1])
        out, column = {}, 0
        for k, dimension in enumerate(self.dimensions):
            # Along dimension k, every other dimension at its first index.
            line = table[tuple(slice(None) if j == k else 0 for j in range(len(self.shape)))]
            for name in dimension.coordinates:
                out[name] = (dimension.name, line[:, column])
                column += 1
        return out
