"""Articulated trajectory planner: a tree of clips (one per direction per level), their poses and 2-D frame stamps.

Level 1 starts every direction's clip at the input view; each later level starts new clips at the last frame of each
clip of the level before (the anchor), so large camera motion is reached by chaining small controllable ones. A clip
that undoes its parent (left then right) is skipped when `skip_backtracking` is set, as in the paper.

Views are numbered globally: view 0 is the input view; frame 0 of a clip is its anchor (an existing view), frames
1..T-1 are new views. Each new view's predecessor is the frame before it on its clip, so the chain pairs of the
paper's matching stage are exactly the tree's edges: views - 1 of them.

A user's own clips come from a camera-path file (`trajectory.file`, docs/conventions.md "Camera paths"): the same
tree, read instead of planned, validated and stamped as the planner stamps its clips. `camera_path` writes a plan in
that format, so a preset can be exported, edited and read back.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lift_core.cameras import axis_angle_to_rotmat, make_c2w, nerfstudio_to_c2w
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
        directions = list(dict.fromkeys(c.direction for c in self.clips if c.level == 1))
        frames = len(self.clips[0].views)
        return {
            "clips": len(self.clips),
            "views": self.num_views,
            "levels": self.levels,
            "directions": directions,
            "chain_pairs": len(self.chain_pairs()),
            "frames_per_clip": frames,
            "skip_backtracking": self.settings.skip_backtracking,
            "paper_formula_L": paper_frame_count(frames, len(directions)),
            "source": self.settings.file or "planned",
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
    if direction.name in ("left", "right"):        # the vertical axis leant back by the elevation, about x
        rot_axis = axis_angle_to_rotmat(np.array([1.0, 0.0, 0.0]), np.radians(direction.elevation)) @ rot_axis
    R = axis_angle_to_rotmat(rot_axis, np.radians(direction.step * k))
    pivot = np.array([0.0, 0.0, direction.pivot_distance])
    return make_c2w(R, pivot - R @ pivot)


class _Tree:
    """The growing lists of a plan: views (c2w, step counts, predecessor, clip) and clips."""

    def __init__(self):
        self.c2w: list[np.ndarray] = [np.eye(4)]
        self.steps: list[np.ndarray] = [np.zeros(2)]   # signed step counts along (t_i, t_j)
        self.predecessor: list[int] = [-1]
        self.clip_of_view: list[str | None] = [None]
        self.clips: list[Clip] = []

    def add_clip(self, clip_id: str, level: int, direction: str, parent: Clip | None, anchor: int,
                 poses: list[np.ndarray]) -> Clip:
        """Append a clip starting at view `anchor` whose new views have the poses `poses` (frames 1..T-1); frame k is
        k steps from the anchor along `direction`'s stamp axis."""
        axis, sign = _STAMP_AXIS[direction]
        views = [anchor]
        for k, pose in enumerate(poses, start=1):
            self.c2w.append(pose)
            s = self.steps[anchor].copy()
            s[axis] += sign * k
            self.steps.append(s)
            self.predecessor.append(views[-1])
            self.clip_of_view.append(clip_id)
            views.append(len(self.c2w) - 1)
        clip = Clip(clip_id, level, direction, None if parent is None else parent.id, tuple(views))
        self.clips.append(clip)
        return clip

    def plan(self, settings: TrajectorySettings) -> Plan:
        return Plan(settings, tuple(self.clips), np.stack(self.c2w), _stamps(self.steps), np.array(self.predecessor),
                    tuple(self.clip_of_view))


def plan_trajectory(settings: TrajectorySettings) -> Plan:
    """Plan the articulated trajectory tree for `settings` (or read it from `settings.file`); see `Plan` for
    conventions."""
    if settings.file:
        return plan_from_camera_path(read_camera_path(settings.file, settings.frames_per_clip), settings)
    T = settings.frames_per_clip
    directions = {d.name: d for d in settings.directions}
    tree = _Tree()
    frontier: list[Clip | None] = [None]      # clips whose last view anchors the next level; None = input view
    for level in range(1, settings.levels + 1):
        next_frontier: list[Clip] = []
        for parent in frontier:
            anchor = 0 if parent is None else parent.views[-1]
            for name, direction in directions.items():
                if parent is not None and settings.skip_backtracking and OPPOSITE[name] == parent.direction:
                    continue
                clip_id = name if parent is None else f"{parent.id}/{name}"
                poses = [tree.c2w[anchor] @ direction_motion(direction, k) for k in range(1, T)]
                next_frontier.append(tree.add_clip(clip_id, level, name, parent, anchor, poses))
        frontier = next_frontier
    return tree.plan(settings)


def _stamps(steps: list[np.ndarray]) -> np.ndarray:
    """Signed step counts along (t_i, t_j) -> stamps in [-1, 1], each axis divided by its largest count."""
    steps_arr = np.stack(steps)
    extent = np.abs(steps_arr).max(axis=0)
    return np.divide(steps_arr, extent, out=np.zeros_like(steps_arr), where=extent > 0)


# --- camera-path files -----------------------------------------------------------------------------------------------

CAMERA_PATH_FORMAT = "lift3d-camera-path"
_POSE_TOL = 1e-5


class CameraPathError(ValueError):
    """A camera-path file is wrong; the message names the file, the clip and the frame, and what to fix."""


def camera_path(plan: Plan) -> dict:
    """Return `plan` as a camera-path document (the format `trajectory.file` reads; docs/conventions.md)."""
    frame_in_clip = {}
    for c in plan.clips:
        for k, v in enumerate(c.views):
            frame_in_clip.setdefault(v, (c.id, k))
    clips = []
    for c in plan.clips:
        entry = {"id": c.id, "direction": c.direction, "parent": c.parent}
        if c.parent is not None:
            entry["anchor_frame"] = frame_in_clip[c.anchor][1]
        entry["poses"] = [np.round(plan.c2w[v], 12).tolist() for v in c.views]
        clips.append(entry)
    return {"format": CAMERA_PATH_FORMAT, "version": 1,
            "convention": "OpenCV camera-to-world 4x4, relative to the input view (the input view = identity)",
            "clips": clips}


def read_camera_path(path: str | Path, frames_per_clip: int = 16) -> dict:
    """Return the camera-path document in `path`: this project's format as it is, a nerfstudio camera-path export
    (`camera_path`: [{"camera_to_world": 16 numbers, ...}], OpenGL axes) made relative to its first camera (the input
    view) and cut into chained clips of `frames_per_clip` frames, each anchored on the last frame of the one before,
    or a ViewCrafter trajectory `.txt` (`viewcrafter_path`) as one clip of `frames_per_clip` frames, heading where its
    camera goes farthest."""
    path = Path(path).expanduser()
    if path.suffix == ".txt" and path.is_file():        # a ViewCrafter trajectory: one clip from the input view
        poses = viewcrafter_path(path.read_text(), frames_per_clip, path)
        far = int(np.argmax(np.linalg.norm(poses[:, :3, 3], axis=1) + np.linalg.norm(poses[:, :3, 2] - [0, 0, 1],
                                                                                     axis=1)))
        return {"format": CAMERA_PATH_FORMAT, "version": 1, "source": str(path),
                "clips": [{"id": path.stem, "parent": None, "direction": _motion_direction(poses[far]),
                           "poses": poses.tolist()}]}
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise CameraPathError(f"camera path {path}: no such file; write one with `lift3d plan --json --poses`") from None
    except json.JSONDecodeError as exc:
        raise CameraPathError(f"camera path {path}: not JSON ({exc})") from None
    if isinstance(data, dict) and isinstance(data.get("camera_path"), list):
        return _from_nerfstudio(data["camera_path"], frames_per_clip, path)
    if not (isinstance(data, dict) and data.get("format") == CAMERA_PATH_FORMAT and isinstance(data.get("clips"), list)):
        raise CameraPathError(f"camera path {path}: expected {{\"format\": \"{CAMERA_PATH_FORMAT}\", \"clips\": [...]}} "
                              "or a nerfstudio camera-path export with \"camera_path\"")
    return {**data, "source": str(path)}


# ViewCrafter's defaults for its trajectory files (configs/infer_config.py): the input view's elevation in degrees, and
# the orbit radius as a multiple of the centre pixel's depth, which is about the plan's unit depth here.
VIEWCRAFTER_ELEVATION = 5.0
VIEWCRAFTER_RADIUS = 1.0


def _spline(values: list[float], frames: int) -> np.ndarray:
    """ViewCrafter's `txt_interpolation`: a cubic smoothing spline through more than 3 values (ends pinned), linear
    through 2 or 3."""
    from scipy.interpolate import UnivariateSpline

    x, out = np.linspace(0, 1, len(values)), np.linspace(0, 1, frames)
    if len(values) <= 3:
        return np.interp(out, x, values)
    y = UnivariateSpline(x, values, k=3)(out)
    y[0], y[-1] = values[0], values[-1]
    return y


def viewcrafter_path(text: str, frames: int, source: str | Path = "trajectory file",
                     radius: float = VIEWCRAFTER_RADIUS, elevation: float = VIEWCRAFTER_ELEVATION) -> np.ndarray:
    """Return the c2w [frames, 4, 4] (OpenCV, relative to the input view) of a ViewCrafter trajectory file (its
    test/trajs/*.txt: a line of phi values, one of theta, one of r), as its `generate_traj_txt` builds them.

    The camera sits on a sphere about a centre `radius` ahead, in a frame tilted by `elevation` degrees: each frame
    moves the input camera by r x its distance along that frame's z, then turns it by theta about x and phi about
    y; the three lines are interpolated to `frames` values by `_spline`."""
    lines = [line.split() for line in text.splitlines() if line.strip()]
    try:
        phi, theta, r = ([float(v) for v in line] for line in lines[:3])
    except ValueError:
        raise CameraPathError(f"{source}: ViewCrafter trajectory lines must hold numbers (phi, theta, r)") from None
    if len(lines) < 3 or not (phi and theta and r):
        raise CameraPathError(f"{source}: a ViewCrafter trajectory file has three lines: phi, theta and r values")
    angle = np.deg2rad(180.0 - elevation)
    obj = np.eye(4)                      # the centre's frame in the input camera's: y up, z towards the camera
    obj[:3, :3] = [[1, 0, 0], [0, np.cos(angle), np.sin(angle)], [0, -np.sin(angle), np.cos(angle)]]
    obj[2, 3] = radius
    anchor = np.linalg.inv(obj)         # the input camera in the centre's frame
    poses = []
    for th, ph, dr in zip(_spline(theta, frames), _spline(phi, frames), _spline(r, frames) * anchor[2, 3]):
        c2w = anchor.copy()
        c2w[2, 3] += dr
        tx, ty = np.deg2rad(np.float32(th)), np.deg2rad(np.float32(ph))
        rot_x = make_c2w(np.array([[1, 0, 0], [0, np.cos(tx), -np.sin(tx)], [0, np.sin(tx), np.cos(tx)]]), np.zeros(3))
        rot_y = make_c2w(np.array([[np.cos(ty), 0, np.sin(ty)], [0, 1, 0], [-np.sin(ty), 0, np.cos(ty)]]), np.zeros(3))
        poses.append(obj @ rot_y @ rot_x @ c2w)
    return np.stack(poses)


def _from_nerfstudio(cameras: list, frames_per_clip: int, path: Path) -> dict:
    try:
        poses = np.stack([nerfstudio_to_c2w(np.asarray(c["camera_to_world"], dtype=np.float64).reshape(4, 4))
                          for c in cameras])
    except (KeyError, TypeError, ValueError) as exc:
        raise CameraPathError(f"camera path {path}: a nerfstudio camera needs \"camera_to_world\" (16 numbers): "
                              f"{exc}") from None
    if len(poses) < 2:
        raise CameraPathError(f"camera path {path}: {len(poses)} camera(s); a path needs at least 2")
    poses = np.linalg.inv(poses[0]) @ poses
    clips, start, parent = [], 0, None
    while start < len(poses) - 1:
        end = min(start + frames_per_clip, len(poses))
        clip_id = f"path-{len(clips)}"
        clips.append({"id": clip_id, "parent": parent, "poses": poses[start:end].tolist()})
        start, parent = end - 1, clip_id
    return {"format": CAMERA_PATH_FORMAT, "version": 1, "clips": clips, "source": str(path)}


def _motion_direction(rel: np.ndarray) -> str | None:
    """The direction a clip heads, from its last camera relative to its anchor: the larger of the centre's x and y
    displacement (image axes), or, for a camera turning in place, of its viewing direction's."""
    for vector in (rel[:3, 3], rel[:3, 2]):
        x, y = vector[0], vector[1]
        if max(abs(x), abs(y)) > 1e-9:
            return ("right" if x > 0 else "left") if abs(x) >= abs(y) else ("down" if y > 0 else "up")
    return None


def plan_from_camera_path(document: dict, settings: TrajectorySettings) -> Plan:
    """Return the Plan of a camera-path document (`read_camera_path`): clips in file order, each a parent's frame
    (or the input view) followed by its new views. Checked: every pose a rigid 4x4 with a unit rotation, each clip's
    first pose equal to its anchor's, parents before their children, every clip with the same number of frames.
    Stamps are derived as the planner derives them: frame k of a clip is k steps from its anchor along the clip's
    direction (given, or the way its last camera moved)."""
    source = document.get("source", "camera path")
    tree = _Tree()
    c2w, clips = tree.c2w, tree.clips
    by_id: dict[str, Clip] = {}
    if not document["clips"]:
        raise CameraPathError(f"{source}: no clips")
    for n, entry in enumerate(document["clips"]):
        clip_id = str(entry.get("id", f"clip-{n}"))
        where = f"{source}: clip {clip_id!r}"
        if clip_id in by_id:
            raise CameraPathError(f"{where}: the id is used twice; give every clip its own id")
        try:
            poses = np.asarray(entry["poses"], dtype=np.float64)
        except (KeyError, TypeError, ValueError):
            raise CameraPathError(f"{where}: needs \"poses\", a list of 4x4 camera-to-world matrices") from None
        if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(poses) < 2:
            raise CameraPathError(f"{where}: poses have shape {poses.shape}; expected [T >= 2, 4, 4]")
        if clips and len(poses) != len(clips[0].views):
            raise CameraPathError(f"{where}: {len(poses)} frames, but clip {clips[0].id!r} has {len(clips[0].views)}; "
                                  "every clip needs the same number of frames (the generator's clip length)")
        for k, pose in enumerate(poses):
            R = pose[:3, :3]
            if not np.allclose(pose[3], [0, 0, 0, 1], atol=_POSE_TOL) or not np.allclose(R @ R.T, np.eye(3), atol=1e-4) \
                    or np.linalg.det(R) < 0:
                raise CameraPathError(f"{where}, frame {k}: not a rigid camera-to-world pose (its rotation must be "
                                      "orthonormal with determinant +1 and its last row 0 0 0 1)")
        parent_id = entry.get("parent")
        if parent_id is None:
            parent, anchor, level = None, 0, 1
        else:
            parent = by_id.get(str(parent_id))
            if parent is None:
                raise CameraPathError(f"{where}: parent {parent_id!r} is not a clip listed before it")
            frame = entry.get("anchor_frame", len(parent.views) - 1)
            if not (isinstance(frame, int) and 0 <= frame < len(parent.views)):
                raise CameraPathError(f"{where}: anchor_frame {frame!r} is not a frame of clip {parent.id!r} "
                                      f"(0..{len(parent.views) - 1})")
            anchor, level = parent.views[frame], parent.level + 1
        if not np.allclose(poses[0], c2w[anchor], atol=_POSE_TOL):
            raise CameraPathError(f"{where}, frame 0: differs from its anchor (view {anchor}) by "
                                  f"{np.abs(poses[0] - c2w[anchor]).max():.3g}; a clip starts at its anchor's pose")
        direction = entry.get("direction") or _motion_direction(np.linalg.inv(poses[0]) @ poses[-1])
        if direction not in _STAMP_AXIS:
            raise CameraPathError(f"{where}: direction {direction!r}; give one of left, right, up, down (or a clip "
                                  "that moves)")
        by_id[clip_id] = tree.add_clip(clip_id, level, direction, parent, anchor, list(poses[1:]))
    return tree.plan(settings)


def camera_path_poses(path: str | Path) -> np.ndarray:
    """Return every pose [F, 4, 4] of a camera-path file (`read_camera_path`) in order, each clip's anchor frame left
    out after the first clip, for a video to follow."""
    document = read_camera_path(path, frames_per_clip=10**6)
    poses = [np.asarray(c.get("poses", []), dtype=np.float64) for c in document["clips"]]
    frames = [poses[0]] + [p[1:] for p in poses[1:]]
    out = np.concatenate(frames) if frames else np.zeros((0, 4, 4))
    if len(out) < 2 or out.shape[1:] != (4, 4):
        raise CameraPathError(f"{path}: a video path needs at least 2 poses of 4x4")
    return out
