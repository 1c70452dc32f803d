"""The Zarr store: per-image groups by content digest, frame chunking, attributes, the complete-last rule."""

import threading

import numpy as np
import pytest

from lift_core.images import content_digest
from lift_core.store import IncompleteError, Store


def test_frames_round_trip_chunked_per_frame_with_attributes(tmp_path):
    store = Store(tmp_path / "ws.zarr")
    group = store.image_group(content_digest(b"fake image bytes"))
    frames = np.random.default_rng(0).integers(0, 255, (5, 16, 24, 3), dtype=np.uint8)
    path = store.write_array(f"{group}/clips/left", "frames", frames, attrs={"backend": "warp", "weight_free": True})
    depth = np.random.default_rng(1).random((5, 8, 12)).astype(np.float32)
    store.write_array(f"{group}/clips/left", "depth", depth, attrs={"kind": "depth", "units": "scene"})
    store.mark_complete(f"{group}/clips/left", clip="left")
    back, attrs = store.read_array(path)
    assert np.array_equal(back, frames) and attrs == {"backend": "warp", "weight_free": True}
    assert store.chunks(path) == (1, 16, 24, 3)
    assert np.array_equal(store.read_array(f"{group}/clips/left/depth")[0], depth)


def test_readers_refuse_incomplete_groups_and_rewrites_reset_completion(tmp_path):
    store = Store(tmp_path / "ws.zarr")
    path = store.write_array("images/x/align", "c2w", np.eye(4)[None])
    with pytest.raises(IncompleteError, match="not complete"):
        store.read_array(path)
    store.mark_complete("images/x/align")
    assert store.read_array(path)[0].shape == (1, 4, 4)
    store.write_array("images/x/align", "c2w", np.eye(4)[None] * 2)      # a re-run starts writing again
    assert not store.is_complete("images/x/align")


def test_parallel_writers_on_different_groups(tmp_path):
    store = Store(tmp_path / "ws.zarr")

    def write(clip):
        frames = np.full((3, 8, 8, 3), len(clip), np.uint8)
        store.write_array(f"images/d/clips/{clip}", "frames", frames)
        store.mark_complete(f"images/d/clips/{clip}")

    threads = [threading.Thread(target=write, args=(c,)) for c in ("left", "right", "up", "down")]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    reopened = Store(tmp_path / "ws.zarr")
    for clip in ("left", "right", "up", "down"):
        assert reopened.read_array(f"images/d/clips/{clip}/frames")[0].max() == len(clip)


def test_content_digest_is_of_the_bytes():
    assert content_digest(b"a") == content_digest(b"a") != content_digest(b"b")
    assert len(content_digest(b"a")) == 64
