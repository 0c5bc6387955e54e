"""Dense 2D teachers: MaskCLIP (ViT, ResNet), DINO, the sim-oracle, and field baselines.

Public API: ``TEACHERS`` (name -> ``TeacherSpec``), ``get_spec``,
``get_teacher``, ``get_text_encoder``, ``extract_features``, ``load_features``,
``FeatureMaps``, ``MissingWeightsError``. Importing this package builds no model
(``factory`` builds them on request).
"""

from f3rm_drake.teachers.base import FeatureMaps
from f3rm_drake.teachers.cache import CorruptCacheError, extract_features, load_features
from f3rm_drake.teachers.factory import get_teacher, get_text_encoder
from f3rm_drake.teachers.registry import TEACHERS, TeacherSpec, get_spec
from f3rm_drake.teachers.weights import MissingWeightsError

__all__ = ["TEACHERS", "TeacherSpec", "FeatureMaps", "CorruptCacheError", "MissingWeightsError",
           "extract_features", "load_features", "get_spec", "get_teacher", "get_text_encoder"]
