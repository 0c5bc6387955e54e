"""Render label ids shared by the world, the scene generator and the scan (no Drake).

0 background, 50 table top, 60 robot (arm, hand, selfie stick, camera);
object parts get consecutive labels from 100 in scene order.
"""

import numpy as np

BACKGROUND_LABEL = 0
TABLE_LABEL = 50
ROBOT_LABEL = 60
FIRST_OBJECT_LABEL = 100

#: Label entries of the fixed (non-object) labels, as in the ground-truth ``labels`` dict.
FIXED_LABELS = {
    BACKGROUND_LABEL: {"object": "background", "part": "background", "description": "background",
                       "category": "background"},
    TABLE_LABEL: {"object": "table", "part": "table", "description": "a wooden table", "category": "table"},
    ROBOT_LABEL: {"object": "robot", "part": "robot", "description": "a robot arm", "category": "robot"},
}


def static_scene_mask(labels: np.ndarray) -> np.ndarray:
    """(H, W) bool of a label image: True on the table and objects, False on the robot (it moves
    between views) and the background (nothing within reach: no field can hold it)."""
    labels = np.asarray(labels)
    return (labels != ROBOT_LABEL) & (labels != BACKGROUND_LABEL)
