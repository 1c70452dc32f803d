"""A lift run in the browser with viser (the viewer of the nerfstudio and gsplat projects): the Gaussians as splats,
the input camera (red) and every generated camera (blue) as frustums, a click on one showing its frame in the side
panel, the registration's point cloud behind a toggle, and the novel-view loop as a curve with a slider that puts the
browser's camera on it. `read_run_scene` gathers what is shown from a run folder (plain arrays); `Viewer` serves it.

World coordinates are the run's (OpenCV: the input camera at the origin looking down +z, y down), so the viewer's up
is -y and it opens behind the input camera, looking where it looks."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
import trimesh

from lift_core.cameras import rotmat_to_quat_wxyz
from lift_core.export import read_transforms_json, video_path
from lift_core.splatting.gaussians import SH_C0, load_ply, world_covariances
from lift_core.trajectory import Plan

INPUT_COLOUR = (220, 40, 40)
GENERATED_COLOUR = (40, 90, 220)
PATH_COLOUR = (255, 160, 0)


@dataclass
class RunScene:
    """What the viewer shows of a run folder."""

    centers: np.ndarray          # [N, 3] Gaussian means
    covariances: np.ndarray      # [N, 3, 3] R diag(s^2) R^T
    rgbs: np.ndarray             # [N, 3] in [0, 1]: the view-independent (DC) colour
    opacities: np.ndarray        # [N, 1]
    c2w: np.ndarray              # [V, 4, 4] OpenCV, view 0 the input camera
    K: np.ndarray                # [3, 3] of the frames
    size: tuple[int, int]        # (width, height) of the frames
    frames: list[Path]           # one image file per view
    points: np.ndarray           # [P, 3] registration point cloud
    point_colours: np.ndarray    # [P, 3] uint8
    path: np.ndarray             # [F, 4, 4] OpenCV c2w along the novel-view loop

    @property
    def fov_y(self) -> float:
        return float(2 * np.arctan(self.size[1] / 2 / self.K[1, 1]))

    @property
    def depth(self) -> float:
        """Median distance of the points in front of the input camera: the scene's scale for frustums and the
        opening view."""
        z = (self.points - self.c2w[0, :3, 3]) @ self.c2w[0, :3, 2]
        return float(np.median(z[z > 0])) if (z > 0).any() else 1.0

    @property
    def frustum_size(self) -> float:
        """Half the median distance from a camera to its nearest neighbour (frustums side by side, not stacked),
        at most 4 % of the scene depth."""
        centres = self.c2w[:, :3, 3]
        if len(centres) < 2:
            return 0.04 * self.depth
        distances = np.linalg.norm(centres[:, None] - centres[None], axis=-1) + np.diag(np.full(len(centres), np.inf))
        return float(min(0.5 * np.median(distances.min(axis=1)), 0.04 * self.depth))

    def frame(self, view: int) -> np.ndarray:
        return cv2.cvtColor(cv2.imread(str(self.frames[view])), cv2.COLOR_BGR2RGB)


def read_run_scene(run: str | Path, plan: Plan, path_frames: int, sweep: float) -> RunScene:
    """Gather a run folder's Gaussians (gaussians.ply), cameras and frames (transforms.json, frames/), point cloud
    (points.ply) and the novel-view loop of `plan` (`path_frames` poses reaching `sweep` along the clips)."""
    run = Path(run)
    for name in ("gaussians.ply", "transforms.json", "points.ply"):
        if not (run / name).is_file():
            raise FileNotFoundError(f"{run}: no {name}; pass the --out folder of a finished `lift3d lift`")
    gaussians = load_ply(run / "gaussians.ply", sh_degree=0)
    with torch.no_grad():
        rgbs = (SH_C0 * gaussians.sh[:, 0] + 0.5).clamp(0, 1).numpy()
        scene_covariances = world_covariances(gaussians.quats.double().numpy(), gaussians.scales.double().numpy())
        opacities = gaussians.opacities[:, None].numpy()
    c2w, K, width, height = read_transforms_json(run / "transforms.json")
    cloud = trimesh.load(run / "points.ply")
    return RunScene(centers=gaussians.means.numpy(), covariances=scene_covariances.astype(np.float32), rgbs=rgbs,
                    opacities=opacities, c2w=c2w, K=K, size=(width, height),
                    frames=[run / "frames" / f"{v:04d}.png" for v in range(len(c2w))],
                    points=np.asarray(cloud.vertices), point_colours=np.asarray(cloud.colors)[:, :3],
                    path=video_path(plan, c2w, path_frames, sweep))


def opening_pose(scene: RunScene) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(position, look-at point, up) of the opening view: behind the input camera by half the scene depth, so its
    frustum and the generated ones are in sight, looking at the scene centre the input camera sees."""
    centre, forward, down = scene.c2w[0, :3, 3], scene.c2w[0, :3, 2], scene.c2w[0, :3, 1]
    return centre - 0.5 * scene.depth * forward, centre + scene.depth * forward, -down


class Viewer:
    """The viser server showing one run; `show_view(v)` is what a click on view v's frustum does."""

    def __init__(self, scene: RunScene, host: str = "127.0.0.1", port: int = 8080):
        try:
            import viser
        except ImportError:
            raise RuntimeError("lift3d view needs viser: pip install -e \".[viewer]\"") from None
        self.scene = scene
        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self.server.scene.set_up_direction("-y")
        position, look_at, up = opening_pose(scene)
        self.server.initial_camera.position = tuple(position)
        self.server.initial_camera.look_at = tuple(look_at)
        self.server.initial_camera.up = tuple(up)
        self.server.initial_camera.fov = scene.fov_y
        self.server.initial_camera.near = 0.01 * scene.depth
        self._add_scene()
        self._add_panel()

    @property
    def address(self) -> str:
        return f"http://{self.server.get_host()}:{self.server.get_port()}"

    def _add_scene(self) -> None:
        s, scene = self.server.scene, self.scene
        self.splats = s.add_gaussian_splats("/gaussians", centers=scene.centers, covariances=scene.covariances,
                                            rgbs=scene.rgbs, opacities=scene.opacities)
        width, height = scene.size
        self.frustums = []
        for view, pose in enumerate(scene.c2w):
            frustum = s.add_camera_frustum(f"/cameras/{view:04d}", fov=scene.fov_y, aspect=width / height,
                                           scale=scene.frustum_size, thickness=1.5, thickness_units="screen",
                                           color=INPUT_COLOUR if view == 0 else GENERATED_COLOUR,
                                           wxyz=rotmat_to_quat_wxyz(pose[:3, :3]), position=pose[:3, 3])
            frustum.on_click(lambda _event, view=view: self.show_view(view))
            self.frustums.append(frustum)
        self.points = s.add_point_cloud("/points", points=scene.points.astype(np.float32),
                                        colors=scene.point_colours.astype(np.uint8),
                                        point_size=0.004 * scene.depth, visible=False)
        self.path = s.add_spline_catmull_rom("/path", points=scene.path[:, :3, 3], closed=True,
                                             thickness=3.0, thickness_units="screen", color=PATH_COLOUR)

    def _add_panel(self) -> None:
        gui = self.server.gui
        self.show_splats = gui.add_checkbox("Gaussians", initial_value=True)
        self.show_splats.on_update(lambda _: setattr(self.splats, "visible", self.show_splats.value))
        self.show_points = gui.add_checkbox("Point cloud", initial_value=False)
        self.show_points.on_update(lambda _: setattr(self.points, "visible", self.show_points.value))
        self.path_slider = gui.add_slider("Novel-view path", min=0, max=len(self.scene.path) - 1, step=1,
                                          initial_value=0)
        self.path_slider.on_update(lambda _: self.put_cameras_on_path(int(self.path_slider.value)))
        self.caption = gui.add_markdown("Click a camera to see its frame.")
        self.frame = gui.add_image(np.zeros((8, 8, 3), np.uint8), label="frame", visible=False)

    def show_view(self, view: int) -> None:
        """Show view `view`'s frame in the panel (a click on its frustum)."""
        kind = "the input photo" if view == 0 else "a generated frame"
        self.caption.content = f"**View {view}** ({kind}, frames/{view:04d}.png)"
        self.frame.image = self.scene.frame(view)
        self.frame.visible = True

    def put_cameras_on_path(self, index: int) -> None:
        """Put every connected browser's camera on pose `index` of the novel-view loop."""
        pose = self.scene.path[index]
        for client in self.server.get_clients().values():
            with client.atomic():
                client.camera.wxyz = rotmat_to_quat_wxyz(pose[:3, :3])
                client.camera.position = pose[:3, 3]

    def stop(self) -> None:
        self.server.stop()
