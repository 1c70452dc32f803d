"""Prefect tasks, one per stage unit of a lift (`stages`, `outputs`) and of an evaluation (`evaluation`): each keys its
cache by the content of its inputs (`workspace.StageCache`), reads its inputs from the workspace's Zarr store, calls
one lift_core function, writes its output group and returns a small `StageRef`; `report` writes the run report and
`progress` the progress lines."""
