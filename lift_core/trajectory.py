"""Articulated trajectory planner: a tree of clips (one per direction per level), their poses and 2-D frame stamps.

Level 1 starts every direction's clip at the input view; each later level starts new clips at the last frame of each
clip of the level before (the anchor), so large camera motion is reached by chaining small controllable ones. A clip
that undoes its parent (left then right) is skipped when `skip_backtracking` is set, as in the paper.

Views are numbered globally: view 0 is the input view; frame 0 of a clip is its anchor (an existing view), frames
1..T-1 are new views. Each new view's predecessor is the frame before it on its clip, so the chain pairs of the
paper's matching stage are exactly the tree's edges: views - 1 of them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from lift_core.cameras import axis_angle_to_rotmat, make_c2w
from lift_core.config import OPPOSITE, DirectionSettings, TrajectorySettings

# Unit motion direction in OpenCV camera axes (x right, y down): where the camera goes.
_AXIS = {"left": np.array([-1.0, 0.0, 0.0]), "right": np.array([1.0, 0.0, 0.0]),
         "up": np.array([0.0, -1.0, 0.0]), "down": np.array([0.0, 1.0, 0.0])}
# Which stamp coordinate a direction advances: 0 = t_i (horizontal), 1 = t_j (vertical), and its sign.
_STAMP_AXIS = {"left": (0, -1.0), "right": (0, 1.0), "up": (1, -1.0), "down": (1, 1.0)}


@dataclass(frozen=True)
class Clip:
    """One generated clip: `views[0]` is its anchor (the parent's last view, or view 0), the rest are new views."""

    id: str                 # e.g. "left" on level 1, "left/up" on level 2
    level: int              # 1-based
    direction: str
    parent: str | None      # parent clip id, None on level 1
    views: tuple[int, ...]  # global view indices, T of them

    @property
    def anchor(self) -> int:
        return self.views[0]


@dataclass(frozen=True)
class Plan:
    """A planned articulated trajectory.

    c2w: [V, 4, 4] float64 OpenCV camera-to-world of every view relative to the input view (view 0 = identity).
    stamps: [V, 2] float64 (t_i horizontal, t_j vertical) in [-1, 1], (0, 0) at the input view; positive t_i is to the
        right, positive t_j is down (the image axes).
    predecessor: [V] int, the previous view on each view's trajectory (-1 for the input view).
    """

    settings: TrajectorySettings
    clips: tuple[Clip, ...]
    c2w: np.ndarray
    stamps: np.ndarray
    predecessor: np.ndarray
    clip_of_view: tuple[str | None, ...] = field(repr=False)

    @property
    def num_views(self) -> int:
        return len(self.predecessor)

    @property
    def levels(self) -> int:
        return max(c.level for c in self.clips)

    def chain_pairs(self) -> list[tuple[int, int]]:
        """Return the (predecessor, view) edges of the tree: views - 1 pairs."""
        return [(int(p), v) for v, p in enumerate(self.predecessor) if p >= 0]

    def clip(self, clip_id: str) -> Clip:
        for c in self.clips:
            if c.id == clip_id:
                return c
        raise KeyError(f"no clip {clip_id!r} in this plan; clips: {[c.id for c in self.clips]}")

    def clip_c2w(self, clip: Clip) -> np.ndarray:
        """Return the clip's poses [T, 4, 4] relative to its anchor (first = identity), as a generator takes them."""
        poses = self.c2w[list(clip.views)]
        return np.linalg.inv(poses[0]) @ poses

    def levels_of_clips(self) -> list[list[Clip]]:
        """Return the clips grouped by level: clips of one level are independent of each other."""
        return [[c for c in self.clips if c.level == lv] for lv in range(1, self.levels + 1)]

    def summary(self) -> dict:
        """Return the plan's headline counts as a JSON-ready dict."""
        return {
            "clips": len(self.clips),
            "views": self.num_views,
            "levels": self.levels,
            "directions": [d.name for d in self.settings.directions],
            "chain_pairs": len(self.chain_pairs()),
            "frames_per_clip": self.settings.frames_per_clip,
            "skip_backtracking": self.settings.skip_backtracking,
            "paper_formula_L": paper_frame_count(self.settings.frames_per_clip, len(self.settings.directions)),
        }


def paper_frame_count(l: int, D: int) -> int:
    """Return the paper's frame count L = l*D + (l-1)(D-1); see docs/trajectory.md for how it relates to the plan."""
    return l * D + (l - 1) * (D - 1)


def direction_motion(direction: DirectionSettings, k: int) -> np.ndarray:
    """Return the c2w [4, 4] of frame k of a clip along `direction`, relative to the clip's anchor camera."""
    axis = _AXIS[direction.name]
    if direction.motion == "translate":
        return make_c2w(np.eye(3), axis * direction.step * k)
    # Orbit: rotate the camera about the pivot p = (0, 0, d) so that it keeps looking at p. The centre moves by
    # p - R p, which heads along `axis` for a rotation about axis x forward.
    rot_axis = np.cross(axis, np.array([0.0, 0.0, 1.0]))
    R = axis_angle_to_rotmat(rot_axis, np.radians(direction.step * k))
    pivot = np.array([0.0, 0.0, direction.pivot_distance])
    return make_c2w(R, pivot - R @ pivot)


def plan_trajectory(settings: TrajectorySettings) -> Plan:
    """Plan the articulated trajectory tree for `settings`; see `Plan` for conventions."""
    T = settings.frames_per_clip
    directions = {d.name: d for d in settings.directions}
    c2w: list[np.ndarray] = [np.eye(4)]
    steps: list[np.ndarray] = [np.zeros(2)]   # signed step counts along (t_i, t_j)
    predecessor: list[int] = [-1]
    clip_of_view: list[str | None] = [None]
    clips: list[Clip] = []

    frontier: list[Clip | None] = [None]      # clips whose last view anchors the next level; None = input view
    for level in range(1, settings.levels + 1):
        next_frontier: list[Clip] = []
        for parent in frontier:
            anchor = 0 if parent is None else parent.views[-1]
            for name, direction in directions.items():
                if parent is not None and settings.skip_backtracking and OPPOSITE[name] == parent.direction:
                    continue
                clip_id = name if parent is None else f"{parent.id}/{name}"
                views = [anchor]
                axis, sign = _STAMP_AXIS[name]
                for k in range(1, T):
                    c2w.append(c2w[anchor] @ direction_motion(direction, k))
                    s = steps[anchor].copy()
                    s[axis] += sign * k
                    steps.append(s)
                    predecessor.append(views[-1])
                    clip_of_view.append(clip_id)
                    views.append(len(c2w) - 1)
                clip = Clip(clip_id, level, name, None if parent is None else parent.id, tuple(views))
                clips.append(clip)
                next_frontier.append(clip)
        frontier = next_frontier

    steps_arr = np.stack(steps)
    extent = np.abs(steps_arr).max(axis=0)
    stamps = np.divide(steps_arr, extent, out=np.zeros_like(steps_arr), where=extent > 0)
    return Plan(settings, tuple(clips), np.stack(c2w), stamps, np.array(predecessor), tuple(clip_of_view))
