"""Feature fields: density, colour and distilled teacher features over 3D space.

``train_field`` builds one from a scan (``fusion``: TSDF + distilled heads;
``nerf``: hash-grid NeRF then a distilled feature field), ``load_field`` reads
a scene directory back. See ``docs/fields.md``.
"""

from f3rm_drake.fields.base import FeatureField
from f3rm_drake.fields.scene import load_field
from f3rm_drake.fields.training import train_field

__all__ = ["FeatureField", "load_field", "train_field"]
