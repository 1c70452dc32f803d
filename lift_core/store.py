"""The Zarr layout of a workspace (docs/architecture.md, Storage): one Zarr v3 store, a group per input image keyed by the
content digest of its bytes (and per dataset scene), arrays with their conventions in attributes.

    images/<digest>/                       attrs: source name, size, complete
        clips/<clip id>/frames             (T, H, W, 3) uint8, chunks (1, H, W, 3)
        <stage>/<array>                    float32 pointmaps, depth, confidences (Blosc lz4), small poses/intrinsics

A group is complete only when its `complete` attribute is written, and it is written last; readers refuse incomplete
groups, so a crash mid-stage never passes for a result. Zarr has no locking: each group (a clip, a stage) has one
writer, and parallel writers use different groups.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import zarr
from zarr.codecs import BloscCodec

FAST_CODEC = BloscCodec(cname="lz4", clevel=5, shuffle="bitshuffle")


class IncompleteError(RuntimeError):
    """A group was read before its writer marked it complete (crashed or still running)."""


class Store:
    """A workspace's Zarr store rooted at a folder (or any store URL zarr accepts)."""

    def __init__(self, root: str | Path):
        self.root = str(root)
        self._group = zarr.open_group(self.root, mode="a")

    @staticmethod
    def image_group(digest: str) -> str:
        """The group of the input image whose bytes have this digest."""
        return f"images/{digest}"

    def write_array(self, group: str, name: str, array: np.ndarray, chunks: tuple[int, ...] | None = None,
                    attrs: dict | None = None) -> str:
        """Write `array` as `<group>/<name>` (replacing an earlier one) with `attrs`; return its path. Images
        (uint8, last axis 3) are chunked per frame, other arrays in one chunk unless `chunks` says otherwise."""
        array = np.asarray(array)
        if chunks is None:
            chunks = (1,) + array.shape[1:] if array.dtype == np.uint8 and array.ndim == 4 else array.shape
        g = self._group.require_group(group)
        if "complete" in g.attrs:
            del g.attrs["complete"]                 # rewriting a group makes it incomplete until marked again
        a = g.create_array(name, shape=array.shape, chunks=chunks, dtype=array.dtype, compressors=[FAST_CODEC],
                           overwrite=True)
        a[...] = array
        if attrs:
            a.attrs.update(attrs)
        return f"{group}/{name}"

    def mark_complete(self, group: str, **attrs) -> None:
        """Write the group's attributes, then `complete = True` as the very last write."""
        g = self._group.require_group(group)
        g.attrs.update(attrs)
        g.attrs["complete"] = True

    def set_attrs(self, group: str, **attrs) -> None:
        """Update a group's descriptive attributes (never `complete`: that is `mark_complete`'s)."""
        self._group.require_group(group).attrs.update(attrs)

    def group_attrs(self, group: str) -> dict:
        """Return a complete group's attributes; raise IncompleteError otherwise."""
        if not self.is_complete(group):
            raise IncompleteError(f"{self.root}: group {group!r} is not complete; re-run the stage that writes it")
        return dict(self._group[group].attrs)

    def is_complete(self, group: str) -> bool:
        try:
            return bool(self._group[group].attrs.get("complete", False))
        except KeyError:
            return False

    def read_array(self, path: str) -> tuple[np.ndarray, dict]:
        """Return (array, attrs) of `<group>/<name>`; raise IncompleteError if its group is not complete."""
        group, _, name = path.rpartition("/")
        if not self.is_complete(group):
            raise IncompleteError(f"{self.root}: group {group!r} is not complete (its writer crashed or is still "
                                  "running); re-run the stage that writes it")
        a = self._group[path]
        return a[...], dict(a.attrs)

    def has_array(self, path: str) -> bool:
        """Whether the array `<group>/<name>` exists (complete or not)."""
        try:
            self._group[path]
        except KeyError:
            return False
        return True

    def chunks(self, path: str) -> tuple[int, ...]:
        return tuple(self._group[path].chunks)
