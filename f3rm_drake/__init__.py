"""f3rm-drake: Feature Fields for Robotic Manipulation (F3RM) in Drake.

The core algorithms (``teachers``, ``fields``, ``grasping``) are plain
PyTorch / numpy and never import Drake; ``f3rm_drake.systems`` wraps them as
Drake LeafSystems.
"""

__version__ = "0.1.0"
