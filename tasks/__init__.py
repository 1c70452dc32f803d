"""Prefect tasks, one per stage (cache keys, Zarr in/out, logging): not written yet; see the README status."""
