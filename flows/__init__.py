"""Flows that chain the tasks, and the `lift3d` command line (it drives flows, so it lives here, on top)."""
