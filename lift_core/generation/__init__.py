"""Frame generators behind one protocol (`FrameGenerator`) and the articulated runner that executes a plan."""

from lift_core.generation.base import ClipRequest, FrameGenerator, run_plan

__all__ = ["ClipRequest", "FrameGenerator", "run_plan"]
