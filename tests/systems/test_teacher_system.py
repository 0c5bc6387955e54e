"""TeacherSystem: the Drake wrapper gives the same FeatureMaps as extract_features."""

from __future__ import annotations

import numpy as np

from f3rm_drake.teachers import load_features


def test_teacher_system_outputs_cached_feature_maps(tiny_scan):
    from f3rm_drake.systems.teacher_system import TeacherSystem

    system = TeacherSystem("sim-oracle")
    context = system.CreateDefaultContext()
    system.get_input_port(0).FixValue(context, str(tiny_scan))
    fm = system.get_output_port(0).Eval(context)
    assert fm.teacher == "sim-oracle" and fm.features.shape == (12, 11, 20, 384)
    assert np.array_equal(fm.features, load_features(tiny_scan, "sim-oracle").features)
    assert system.get_output_port(0).Eval(context) is fm  # cached per input


def test_oracle_on_a_rendered_scan_separates_mug_from_table(tiny_scan):
    """On the real renderer's labels, the query 'a mug' is closest to cells labelled mug."""
    from f3rm_drake.data.scan import ScanDataset
    from f3rm_drake.teachers import extract_features, get_text_encoder

    scan = ScanDataset.load(tiny_scan)
    fm = extract_features(tiny_scan, "sim-oracle", progress=False)
    q = get_text_encoder("sim-oracle")(["a mug"])[0].numpy()
    labels = {int(k): v for k, v in scan.ground_truth["labels"].items()}
    mug_ids = [k for k, v in labels.items() if v["category"] == "mug"]
    mug_cells, table_cells = [], []
    for i in range(len(scan)):
        lab = scan.load_labels(i)[: 11 * 8, : 20 * 8].reshape(11, 8, 20, 8).transpose(0, 2, 1, 3)
        lab = lab.reshape(11, 20, 64)
        f = np.asarray(fm.features[i], dtype=np.float32)
        f /= np.linalg.norm(f, axis=-1, keepdims=True)
        mug_cells.append(f[np.isin(lab, mug_ids).mean(-1) >= 0.9])
        table_cells.append(f[(lab == 50).all(-1)])
    mug, table = np.concatenate(mug_cells), np.concatenate(table_cells)
    assert len(mug) and len(table)
    assert (mug @ q).min() > (table @ q).max()
