"""Feature fields: density, colour and distilled teacher features over 3D space.

``train_field`` builds one from a scan (``fusion``: TSDF + distilled heads;
``nerf``: hash-grid NeRF then a distilled feature field), ``ensure_field`` loads
a scan's field from its scene directory or trains it there, ``save_field`` and
``load_field`` write and read a scene directory. Whole fields are here
(``base``, ``bounded``, ``fusion``, ``nerf``, ``synthetic``), the parts they are
built from in ``components``. See ``docs/fields.md``.
"""

from f3rm_drake.fields.base import FeatureField
from f3rm_drake.fields.scene import load_field, save_field
from f3rm_drake.fields.training import ensure_field, train_field

__all__ = ["FeatureField", "ensure_field", "load_field", "save_field", "train_field"]
