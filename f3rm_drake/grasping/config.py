"""Parameters of grasp inference (:class:`InferenceConfig`) and its named presets (:data:`PRESETS`).

``InferenceConfig()`` is the paper's demo-driven inference; ``preset(name)`` gives the paper's
language-guided one and the evaluation pipeline's settings (``docs/grasping.md``).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from f3rm_drake.frames import WORKSPACE_MAX, WORKSPACE_MIN
from f3rm_drake.grasping.task import DEFAULT_VOXEL_SIZE

#: LERF's canonical negatives (paper Sec. 3.3).
LERF_NEGATIVES = ("object", "things", "stuff", "texture")
#: How a language query picks its task: ``InferenceConfig.retrieval``.
RETRIEVAL_METHODS = ("text", "fit")
#: How the poses are ordered: ``InferenceConfig.ranking``.
RANKINGS = ("paper", "geometric")


@dataclasses.dataclass
class GeometryConfig:
    """How a pose's grasp is read from the field's density (``grasping.geometry``) and searched for."""

    #: Rays across each pad (along G's x, along its approach z) that look for the object between the pads.
    pad_rays: tuple = (3, 5)
    #: Step (m) of the samples along the closing axis; a sample whose alpha over this step is >= 0.5 is solid.
    sample_step: float = 0.002
    #: A pad ray touches when its contact is this close (m) to the pad's first contact (the pad's give).
    contact_tolerance: float = 0.004
    #: Coulomb friction assumed at the pads: contact normals within atan(friction) of the closing axis hold.
    friction: float = 0.5
    #: Narrowest and widest extent (m) between the pads that the hand can close on and hold.
    min_width: float = 0.003
    max_width: float = 0.066
    #: The score is the pad contact times this blend of antipodal quality and centring between the pads.
    antipodal_weight: float = 0.6
    #: The approach is clear when the open hand backed off by each of these distances (m) is free.
    approach_backoffs: tuple = (0.04, 0.08)
    #: Refinement: the best-ranked poses refined, and the perturbations tried around each.
    refine_poses: int = 24
    refine_samples: int = 32
    #: Refinement: largest tilt of the approach, roll about it (deg), depth change and sideways shift (m).
    refine_tilt_deg: float = 15.0
    refine_roll_deg: float = 30.0
    refine_depth: float = 0.02
    refine_shift: float = 0.01
    #: Refinement keeps a pose's feature cost within this fraction of its magnitude above the pose's own.
    cost_margin: float = 0.1
    #: Geometric ranking: a pose's key is cost + geometry_weight * (1 - score) * |best cost|.
    geometry_weight: float = 0.3
    #: A grasp is accepted when its score is at least this (and it is closable).
    accept_score: float = 0.5
    #: Language fallback: grasp centres on the selected object, turns of the hand about the approach (over a full
    #: turn: each pinch twice, as the arm may reach only one of the two), depths below the object's top (m).
    centres: int = 48
    yaws: int = 12
    depths: tuple = (0.01, 0.02, 0.035)
    #: Language fallback: approach tilts (deg) from straight down, about the axis across the closing axis.
    tilts_deg: tuple = (0.0, 30.0, -30.0)
    #: A contact counts as on the selected object within this many voxels of it.
    target_dilation: int = 1


@dataclasses.dataclass
class InferenceConfig:
    """Parameters of :func:`infer_poses` / :func:`infer_language`; defaults: the paper's demo-driven values."""

    #: Voxel edge (m), also the delta of alpha = 1 - exp(-sigma delta).
    voxel_size: float = DEFAULT_VOXEL_SIZE
    #: (min xyz, max xyz) of the voxel grid (m), clipped to the field's bounds.
    workspace: tuple = (tuple(WORKSPACE_MIN), tuple(WORKSPACE_MAX))
    #: Voxels with alpha below this are free space.
    alpha_free: float = 0.1
    #: Demo mode: the share of occupied voxels most similar to the task that proposals start from.
    similarity_keep_fraction: float = 0.2
    #: Uniformly random rotations proposed per voxel (the paper's N_r).
    rotations_per_voxel: int = 8
    #: Proposals optimised (the best by cost); sized to a 2-core CPU (the public code optimises all, >= 2048).
    max_poses: int = 256
    #: Proposals first scored at this many of the query points, the best ``screen_keep`` then at all (None: all
    #: at all).
    screen_points: int | None = None
    screen_keep: int = 1024
    #: Adam steps.
    steps: int = 50
    #: Adam learning rate.
    lr: float = 5e-3
    #: Steps before pruning starts.
    prune_after: int = 10
    #: Share of the poses kept at each pruning step (the best by cost).
    keep_fraction: float = 0.975
    #: Pruning never leaves fewer poses than this.
    min_poses: int = 64
    #: A hand voxel with alpha >= this is in the scene.
    collision_alpha: float = 0.2
    #: A pose with at least this many hand voxels in the scene collides.
    collision_max_points: int = 10
    #: Check the fingers' voxels as well as the palm's.
    collision_include_fingers: bool = True
    #: Optimise the best ``max_poses`` proposals whose hand is free (else the best, free or not).
    collision_before_optimisation: bool = False
    #: Lowest world height (m) any point of the open hand may reach; poses are kept above it (None: no floor).
    hand_floor: float | None = float(WORKSPACE_MIN[2])
    #: The hand's glTF meshes for its voxels and hull (else boxes of their size).
    use_hand_meshes: bool = True
    #: Collision-free poses returned.
    num_results: int = 100
    #: Points per field query.
    chunk_points: int = 1 << 16
    #: Optimise against f_alpha cached at the voxels in the task's subspace (``grasping.voxels``); ranking is exact.
    feature_cache: bool = True
    #: The cache also holds the voxels down to this alpha.
    cache_alpha: float = 0.01
    #: Most cache basis vectors spanning the task embedding (and the query).
    subspace_dim: int = 48
    #: Principal directions of the scene's features added to the cache basis.
    scene_pca_dim: int = 4
    #: Seed of the proposals' rotations and the sampled negatives.
    seed: int = 0
    #: Torch device (None: the field's).
    device: str | None = None
    #: Torch dtype of the computation.
    dtype: str = "float32"
    #: Language: fixed negative texts.
    negatives: tuple = LERF_NEGATIVES
    #: Language: object names sampled as extra negatives (paper App. F).
    num_sampled_negatives: int = 4
    #: Language: temperature of the pairwise softmax of query against each negative.
    softmax_temperature: float = 0.1
    #: Language: "text", the task nearest the query (the paper), or "fit", of the ``retrieval_candidates`` nearest
    #: the one whose best collision-free pose has the lowest J_lang.
    retrieval: str = "text"
    #: Language, ``retrieval="fit"``: tasks searched.
    retrieval_candidates: int = 4
    #: Language: tasks searched at once (threads); each search is independent, so the poses do not depend on it.
    search_threads: int = 1
    #: Language: propose only from voxels within this fraction of the query-cosine range below the best (None: all).
    language_focus: float | None = None
    #: Language: search "A next to / beside / near B" as A, proposing on the piece of A nearest to B.
    relations: bool = False
    #: Language, ``relations``: proposals within this distance (m) of A's voxel nearest to B.
    relation_radius: float = 0.15
    #: Language, ``relations``: a piece of A with fewer voxels (stray voxels at another object's edge) is no object
    #: next to B.
    relation_min_voxels: int = 8
    #: "paper": by feature cost alone; "geometric": the best poses refined, then by feature cost and grasp
    #: geometry read from the field (``grasping.geometry``), with the language fallback to a geometric grasp.
    ranking: str = "paper"
    #: The grasp geometry's settings (``ranking="geometric"``).
    geometry: GeometryConfig = dataclasses.field(default_factory=GeometryConfig)

    def validate(self) -> None:
        """ValueError naming the first value out of its range."""
        lo, hi = np.asarray(self.workspace[0]), np.asarray(self.workspace[1])
        if lo.shape != (3,) or hi.shape != (3,) or np.any(lo >= hi):
            raise ValueError(f"workspace must be (min xyz, max xyz) with min < max, got {self.workspace}")
        if self.search_threads < 1:
            raise ValueError(f"search_threads must be >= 1, got {self.search_threads}")
        if self.retrieval not in RETRIEVAL_METHODS or self.retrieval_candidates < 1:
            raise ValueError(f"retrieval must be one of {RETRIEVAL_METHODS} with retrieval_candidates >= 1, got "
                             f"{self.retrieval!r} / {self.retrieval_candidates}")
        if self.language_focus is not None and not 0 <= self.language_focus <= 1:
            raise ValueError(f"language_focus must be None or in [0, 1], got {self.language_focus}")
        if self.relation_radius <= 0:
            raise ValueError(f"relation_radius must be > 0 m, got {self.relation_radius}")
        if self.screen_points is not None and (self.screen_points < 1 or self.screen_keep < 1):
            raise ValueError(f"screen_points must be None or >= 1 and screen_keep >= 1, got {self.screen_points} / "
                             f"{self.screen_keep}")
        if self.ranking not in RANKINGS:
            raise ValueError(f"ranking must be one of {RANKINGS}, got {self.ranking!r}")
        g = self.geometry
        if not 0 < g.min_width < g.max_width or g.sample_step <= 0 or g.friction <= 0:
            raise ValueError(f"geometry: need 0 < min_width < max_width, sample_step > 0 and friction > 0, got "
                             f"{g.min_width} / {g.max_width} / {g.sample_step} / {g.friction}")
        if len(g.pad_rays) != 2 or min(g.pad_rays) < 1 or not 0 <= g.antipodal_weight <= 1:
            raise ValueError(f"geometry: pad_rays must be two counts >= 1 and antipodal_weight in [0, 1], got "
                             f"{g.pad_rays} / {g.antipodal_weight}")


_PAPER_LANGUAGE = {"steps": 200, "lr": 2e-3, "max_poses": 128, "min_poses": 32,
                   "collision_before_optimisation": True, "collision_include_fingers": False}
_PIPELINE_POSE_SEARCH = {"max_poses": 256, "min_poses": 64, "rotations_per_voxel": 32, "ranking": "geometric"}

#: Named settings of ``InferenceConfig``: the fields each changes from its defaults.
PRESETS: dict[str, dict] = {
    # The paper's demo-driven inference.
    "paper-fewshot": {},
    # The paper's language-guided inference; as the public code, colliding proposals dropped, only the palm checked.
    "paper-language": _PAPER_LANGUAGE,
    # The evaluation pipeline's few-shot inference: 32 rotations per voxel, the best 256 optimised, ranked with the
    # grasp geometry (docs/grasping.md).
    "fewshot": _PIPELINE_POSE_SEARCH,
    # The evaluation pipeline's language inference: that search, 60 steps, focus, relations, retrieval by fit, the
    # proposals screened at a quarter of the query points, two tasks searched at once (docs/evaluation.md).
    "language": {**_PAPER_LANGUAGE, **_PIPELINE_POSE_SEARCH, "steps": 60, "language_focus": 0.1, "relations": True,
                 "retrieval": "fit", "screen_points": 25, "search_threads": 2},
}


def preset(name: str, **overrides) -> InferenceConfig:
    """The ``InferenceConfig`` of preset ``name`` (a key of ``PRESETS``) with ``overrides`` applied."""
    if name not in PRESETS:
        raise ValueError(f"unknown inference preset {name!r}; one of {', '.join(PRESETS)}")
    return InferenceConfig(**{**PRESETS[name], **overrides})
