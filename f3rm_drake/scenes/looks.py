"""Named colours and material looks (PBR roughness / metalness) for scene objects."""

from __future__ import annotations

import numpy as np

#: Colour name -> linear-ish RGB in [0, 1].
COLORS = {
    "red": (0.78, 0.10, 0.10),
    "white": (0.92, 0.92, 0.90),
    "blue": (0.12, 0.28, 0.80),
    "green": (0.15, 0.60, 0.22),
    "yellow": (0.95, 0.80, 0.12),
    "orange": (0.95, 0.45, 0.08),
    "purple": (0.50, 0.20, 0.65),
    "black": (0.08, 0.08, 0.09),
    "pink": (0.95, 0.50, 0.65),
    "teal": (0.10, 0.55, 0.55),
    "brown": (0.45, 0.28, 0.14),
    "grey": (0.50, 0.50, 0.52),
    "silver": (0.75, 0.76, 0.78),
    "beige": (0.85, 0.76, 0.58),
}

#: Material name -> (roughness, metallic): how a surface of that material looks.
MATERIALS = {
    "ceramic": (0.25, 0.0),
    "plastic": (0.45, 0.0),
    "metal": (0.30, 0.45),
    "glass": (0.05, 0.0),
    "wood": (0.75, 0.0),
    "rubber": (0.90, 0.0),
    "plush": (1.00, 0.0),
    "cardboard": (0.95, 0.0),
    "paper": (0.90, 0.0),
}


def rgba(color: str, alpha: float = 1.0) -> tuple[float, float, float, float]:
    """RGBA of a named colour (ValueError naming the valid colours otherwise)."""
    if color not in COLORS:
        raise ValueError(f"unknown colour {color!r}; valid: {sorted(COLORS)}")
    return (*COLORS[color], float(alpha))


def look(color: str, material: str) -> dict:
    """Keyword arguments of ``Part`` (rgba, roughness, metallic) for colour + material."""
    if material not in MATERIALS:
        raise ValueError(f"unknown material {material!r}; valid: {sorted(MATERIALS)}")
    roughness, metallic = MATERIALS[material]
    return {"rgba": rgba(color), "roughness": roughness, "metallic": metallic}


def choice(rng: np.random.Generator, options):
    """A deterministic pick from a sequence (numpy's choice would turn strings into numpy strings)."""
    return options[int(rng.integers(len(options)))]
