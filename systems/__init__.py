"""Drake LeafSystems and Diagram assembly (installed as ``f3rm_drake.systems``)."""
