"""``TeacherSystem``: a scan in, its teacher features (``FeatureMaps``) out.

A thin LeafSystem around ``f3rm_drake.teachers.extract_features`` (the
algorithm lives there, with no Drake import). Input port ``scan`` (abstract):
a scan directory (str / Path) or a ``ScanDataset``. Output port ``features``
(abstract): the ``FeatureMaps`` of the configured teacher, computed on first
evaluation (or read from ``<scan>/features/``) and cached per input scan.
"""

from __future__ import annotations

from pathlib import Path

from pydrake.systems.framework import LeafSystem

from f3rm_drake.data.scan import ScanDataset
from f3rm_drake.systems.ports import declare_input, declare_output, read
from f3rm_drake.teachers import FeatureMaps, extract_features, get_teacher


class TeacherSystem(LeafSystem):
    """Computes one teacher's features of the scan on its input port.

    ``teacher``: registry name; the remaining arguments go to ``get_teacher``
    (weights are resolved here, so a missing-weights error surfaces when the
    diagram is built, before any simulation).
    """

    def __init__(self, teacher: str, device: str = "cpu", dtype=None, checkpoint=None,
                 random_init: bool = False, batch_size: int | None = None, progress: bool = False) -> None:
        super().__init__()
        self._teacher = get_teacher(teacher, device=device, dtype=dtype, checkpoint=checkpoint,
                                    random_init=random_init)
        self._batch_size = batch_size
        self._progress = progress
        self._cache: dict[str, FeatureMaps] = {}
        self._scan = declare_input(self, "scan", (str, Path, ScanDataset))
        declare_output(self, "features", FeatureMaps, self._features)

    @property
    def teacher(self):
        return self._teacher

    def _features(self, context) -> FeatureMaps:
        scan = read(self, self._scan, context)
        root = str((scan.root if isinstance(scan, ScanDataset) else Path(scan)).resolve())
        if root not in self._cache:
            self._cache[root] = extract_features(scan if isinstance(scan, ScanDataset) else root,
                                                 self._teacher, batch_size=self._batch_size,
                                                 progress=self._progress)
        return self._cache[root]
