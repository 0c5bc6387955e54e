"""Interactive demo editor: move a Panda-hand marker over a field's point cloud in Meshcat, save the pose.

Sliders set x, y, z (m) and roll, pitch, yaw (rad, X_WG rotation = Rz(yaw) Ry(pitch) Rx(roll)); the
"Save demo" button appends the current X_WG to a demos JSON file (format ``f3rm-drake-demos``).
Run ``DemoEditor(...).run()`` and open the printed Meshcat URL; the pose/save logic is
:meth:`DemoEditor.current_pose` and :meth:`DemoEditor.save`, usable without a browser.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch
from pydrake.geometry import Meshcat, Rgba
from pydrake.math import RigidTransform, RollPitchYaw

from f3rm_drake.grasping.demos import Demo, load_demos, save_demos
from f3rm_drake.grasping.gripper import hand_display_mesh
from f3rm_drake.systems.meshcat_view import frame_workspace, set_point_cloud

SLIDERS = ("x", "y", "z", "roll", "pitch", "yaw")
SAVE_BUTTON = "Save demo"


class DemoEditor:
    """Edits demos of ``task`` in the scene ``scene`` (a directory name recorded in each demo); frames
    ``meshcat``'s camera on the workspace."""

    def __init__(self, meshcat: Meshcat, field, task: str, scene: str, out: str | Path,
                 start: np.ndarray | None = None, voxel: float = 0.0075) -> None:
        from f3rm_drake.fields.visualize import batched, surface_points

        self.meshcat, self.task, self.scene, self.out = meshcat, task, str(scene), Path(out)
        frame_workspace(meshcat)
        pts = surface_points(field, voxel)
        if len(pts):
            with torch.no_grad():
                set_point_cloud(meshcat, "scene", pts.cpu().numpy().astype(float),
                                batched(field.color, pts).cpu().numpy(), voxel)
        vertices, faces = hand_display_mesh()
        meshcat.SetTriangleMesh("hand", vertices.T, faces.T, Rgba(0.9, 0.6, 0.1, 0.8))
        start = np.eye(4) if start is None else np.asarray(start, float)
        rpy = RollPitchYaw(start[:3, :3]).vector()
        lo, hi = field.bounds.cpu().numpy()
        for i, name in enumerate(SLIDERS):
            value = start[i, 3] if i < 3 else rpy[i - 3]
            lim = (float(lo[i]), float(hi[i])) if i < 3 else (-np.pi, np.pi)
            meshcat.AddSlider(name, lim[0], lim[1], 0.001 if i < 3 else 0.01, float(np.clip(value, *lim)))
        meshcat.AddButton(SAVE_BUTTON)
        self._clicks = 0
        self.update()

    def current_pose(self) -> np.ndarray:
        """X_WG (4x4) from the sliders."""
        v = [self.meshcat.GetSliderValue(n) for n in SLIDERS]
        return RigidTransform(RollPitchYaw(v[3:]), v[:3]).GetAsMatrix4()

    def update(self) -> None:
        """Moves the hand marker to the sliders' pose."""
        self.meshcat.SetTransform("hand", RigidTransform(self.current_pose()))

    def save(self, label: str = "") -> Demo:
        """Appends the current pose as a demo to ``out`` (atomically) and returns it."""
        demo = Demo(self.task, self.scene, self.current_pose(), label or f"{self.task} (Meshcat editor)")
        demos = load_demos(self.out) if self.out.exists() else []
        save_demos(self.out, demos + [demo])
        return demo

    def poll(self) -> Demo | None:
        """Updates the marker; saves once per new button click. Returns the saved demo, if any."""
        self.update()
        clicks = self.meshcat.GetButtonClicks(SAVE_BUTTON)
        if clicks > self._clicks:
            self._clicks = clicks
            return self.save()
        return None

    def run(self, period: float = 0.05) -> None:
        """Polls until interrupted (Ctrl-C)."""
        print(f"demo editor at {self.meshcat.web_url()}; press '{SAVE_BUTTON}' to append to {self.out}")
        try:
            while True:
                if (demo := self.poll()) is not None:
                    print(f"saved demo at {np.round(demo.X_WG[:3, 3], 3).tolist()} -> {self.out}")
                time.sleep(period)
        except KeyboardInterrupt:
            pass
