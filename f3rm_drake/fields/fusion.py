"""The ``fusion`` field: TSDF geometry from depth, colour and features distilled into hash grids.

Geometry: the scan's depth images are integrated into an Open3D
``VoxelBlockGrid`` TSDF; its voxels are copied into a dense grid over the
field's bounds and turned into density with a sharp logistic of the
(trilinearly interpolated, hence differentiable) signed distance:
``sigma = sigma_max * sigmoid(-sdf / surface_width)``. Voxels that lie in an
integrated block but were never observed (behind surfaces) count as inside,
space outside every block as empty.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from f3rm_drake.data.registration import RegistrationConfig
from f3rm_drake.data.scan import ScanDataset
from f3rm_drake.fields.bounded import BoundedField
from f3rm_drake.fields.components.heads import FieldHead, HeadConfig, color_head_config


@dataclasses.dataclass
class FusionConfig:
    """Build settings of the fusion field (geometry, heads, distillation)."""

    kind: ClassVar[str] = "fusion"
    voxel_size: float = 0.004
    trunc_voxels: float = 4.0
    depth_max: float = 3.0
    sigma_max: float = 2000.0
    surface_width: float = 0.0015
    feature_head: HeadConfig = dataclasses.field(default_factory=HeadConfig)
    color_head: HeadConfig = dataclasses.field(default_factory=color_head_config)
    # Adam steps of the heads' distillation: small objects need many steps more than many rays a step
    # (docs/notes/2026-12-16-sharper-fusion-fields.md)
    steps: int = 1000
    rays_per_batch: int = 256
    samples_per_ray: int = 1  # one point at the median of the ray's rendering weights
    color_rays_per_view: int = 4096
    lr: float = 1e-2
    depth_window: float = 0.008  # half-width (m) of the rendered window around the observed depth
    # Register the depth views before fusing them (pairwise ICP and a pose graph, data.registration): for
    # scans whose poses are off by more than a voxel (calibration error). The refined poses go to metrics.json.
    pose_refinement: bool = False
    registration: RegistrationConfig = dataclasses.field(default_factory=RegistrationConfig)
    hash_backend: str = "auto"  # heads' hash grids: "auto" (tiny-cuda-nn on CUDA if importable), "torch", "tcnn"


def integrate_tsdf(dataset: ScanDataset, frames: list[int], bounds: np.ndarray, voxel: float,
                   trunc_voxels: float, depth_max: float, progress: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """TSDF of the depth images ``frames`` on a dense grid over ``bounds`` (masked pixels left out).

    Returns (sdf (Nz, Ny, Nx) float32 in units of the truncation distance, in [-1, 1];
    grid bounds (2, 3), the world positions of the first and last grid points).
    """
    import open3d as o3d
    import open3d.core as o3c

    lo = np.floor(np.asarray(bounds[0]) / voxel) * voxel
    n = np.ceil((np.asarray(bounds[1]) - lo) / voxel).astype(int) + 1
    vbg = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight"), attr_dtypes=(o3c.float32, o3c.float32), attr_channels=((1), (1)),
        voxel_size=voxel, block_resolution=8, block_count=max(20000, int(np.prod(n) / 512 * 2)),
        device=o3c.Device("CPU:0"))
    K = o3c.Tensor(dataset.intrinsics.K, dtype=o3c.float64)

    def depth_and_extrinsic(i: int):
        masked_depth = dataset.load_masked_depth(i)
        return (o3d.t.geometry.Image(o3c.Tensor(masked_depth)),
                o3c.Tensor(np.linalg.inv(dataset.frames[i].X_WC), dtype=o3c.float64))

    # Every view updates every block near any view's surface: a block near one view's surface that
    # another view sees as free space in front of its own surface must record it as free (a view
    # integrated into its own blocks only would leave such voxels unobserved, hence solid).
    # The depth is read twice, not held here: the dataset keeps what fits its budget (``DecodedFiles``).
    blocks = []
    for i in tqdm(frames, desc="tsdf blocks", disable=not progress, leave=False):
        depth, extrinsic = depth_and_extrinsic(i)
        blocks.append(vbg.compute_unique_block_coordinates(depth, K, extrinsic, 1.0, depth_max, trunc_voxels).numpy())
    blocks = o3c.Tensor(np.unique(np.concatenate(blocks), axis=0))
    for i in tqdm(frames, desc="tsdf", disable=not progress, leave=False):
        depth, extrinsic = depth_and_extrinsic(i)
        vbg.integrate(blocks, depth, K, extrinsic, 1.0, depth_max, trunc_voxels)
    coords, flat = vbg.voxel_coordinates_and_flattened_indices()
    coords = coords.numpy()
    flat = flat.numpy()
    tsdf = vbg.attribute("tsdf").reshape((-1,)).numpy()[flat]
    weight = vbg.attribute("weight").reshape((-1,)).numpy()[flat]
    sdf = np.ones(tuple(n[::-1]), dtype=np.float32)  # empty space outside integrated blocks
    ijk = np.round((coords - lo) / voxel).astype(int)
    ok = np.all((ijk >= 0) & (ijk < n), axis=1)
    ijk, tsdf, weight = ijk[ok], tsdf[ok], weight[ok]
    sdf[ijk[:, 2], ijk[:, 1], ijk[:, 0]] = np.where(weight > 0, np.clip(tsdf, -1, 1), -1.0)
    return sdf, np.stack([lo, lo + (n - 1) * voxel])


class FusionField(BoundedField):
    """TSDF density grid + hash-grid colour head + hash-grid feature head."""

    kind = "fusion"

    def __init__(self, teacher: str, feature_dim: int, bounds, grid_shape: tuple[int, int, int],
                 trunc: float, sigma_max: float, surface_width: float, color_head: HeadConfig,
                 feature_head: HeadConfig | None) -> None:
        super().__init__(teacher, feature_dim, torch.as_tensor(bounds), render_step=surface_width * 2 / 3,
                         occupancy_resolution=tuple(s - 1 for s in reversed(grid_shape)),
                         intermediate_dim=color_head.hidden_dim)
        self.trunc, self.sigma_max, self.surface_width = float(trunc), float(sigma_max), float(surface_width)
        self.register_buffer("sdf", torch.ones(1, 1, *grid_shape))
        self.color_head = FieldHead(color_head, 3)
        self.feature_head = FieldHead(feature_head, feature_dim) if feature_head is not None else None

    def set_sdf(self, sdf: np.ndarray | torch.Tensor) -> None:
        """Sets the (Nz, Ny, Nx) normalised TSDF and recomputes the occupancy grid."""
        self.sdf.copy_(torch.as_tensor(sdf, dtype=torch.float32).reshape(self.sdf.shape))
        self.update_occupancy()

    def update_occupancy(self) -> None:
        # A cell may hold density when any of its 8 corners is within 6 surface widths of inside.
        cell_min = -F.max_pool3d(-self.sdf * self.trunc, kernel_size=2, stride=1)[0, 0]
        self.occupancy.occupied.copy_((cell_min < 6 * self.surface_width).permute(2, 1, 0))

    def _sdf_m(self, x01: torch.Tensor) -> torch.Tensor:
        g = (x01.clamp(0, 1) * 2 - 1).reshape(1, -1, 1, 1, 3)
        return F.grid_sample(self.sdf, g, mode="bilinear", padding_mode="border", align_corners=True).reshape(-1) \
            * self.trunc

    def _density(self, x01: torch.Tensor) -> torch.Tensor:
        return self.sigma_max * torch.sigmoid(-self._sdf_m(x01) / self.surface_width)

    def _color(self, x01: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.color_head(x01))

    def _feature(self, x01: torch.Tensor) -> torch.Tensor:
        if self.feature_head is None:
            raise ValueError(f"this field was trained without a feature head (teacher {self.teacher!r})")
        return self.feature_head(x01)

    def _intermediate(self, x01: torch.Tensor) -> torch.Tensor:
        return self.color_head.hidden(x01)

    def config_dict(self) -> dict[str, Any]:
        return {"teacher": self.teacher, "feature_dim": self.feature_dim, "bounds": self.bounds.tolist(),
                "grid_shape": list(self.sdf.shape[2:]), "trunc": self.trunc, "sigma_max": self.sigma_max,
                "surface_width": self.surface_width, "color_head": dataclasses.asdict(self.color_head.config),
                "feature_head": dataclasses.asdict(self.feature_head.config) if self.feature_head else None}

    @classmethod
    def from_config(cls, c: dict[str, Any]) -> "FusionField":
        return cls(c["teacher"], c["feature_dim"], c["bounds"], tuple(c["grid_shape"]), c["trunc"], c["sigma_max"],
                    c["surface_width"], HeadConfig.from_dict(c["color_head"]),
                    HeadConfig.from_dict(c["feature_head"]) if c["feature_head"] is not None else None)
