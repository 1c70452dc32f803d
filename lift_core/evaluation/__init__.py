"""Dataset readers, the single-view evaluation protocol and metrics."""
