"""What touches what in a running station: contacts of the fingers with scene
objects, what an object rests on, and which parts of an object the fingers touch
(read from the station's contact results, point pairs and hydroelastic surfaces)."""

from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np
from pydrake.math import RigidTransform

from f3rm_drake.systems.station import Station
from f3rm_drake.systems.world import FINGER_BODIES


@dataclasses.dataclass
class Contact:
    """One contact between a finger and a scene body."""

    finger: str
    object: str
    geometry: str
    p_W: np.ndarray


def _object_of_body(station: Station) -> dict:
    """The object name of each scene-object body index of the station's plant."""
    plant = station.plant
    return {b: name for name, inst in station.objects.items() for b in plant.GetBodyIndices(inst)}


def finger_contacts(station: Station) -> list[Contact]:
    """Contacts between the fingers and scene objects right now."""
    results = station.diagram.GetOutputPort("contact_results").Eval(station.context)
    inspector = station.scene_graph.model_inspector()
    plant = station.plant
    objects = _object_of_body(station)
    fingers = {plant.GetBodyByName(n, station.world.panda).index(): n for n in FINGER_BODIES}
    pairs = []
    for i in range(results.num_point_pair_contacts()):
        info = results.point_pair_contact_info(i)
        pp = info.point_pair()
        pairs.append((pp.id_A, pp.id_B, info.contact_point()))
    for i in range(results.num_hydroelastic_contacts()):
        surface = results.hydroelastic_contact_info(i).contact_surface()
        pairs.append((surface.id_M(), surface.id_N(), surface.centroid()))
    out = []
    for a, b, p in pairs:
        for f_id, o_id in ((a, b), (b, a)):
            f_body = plant.GetBodyFromFrameId(inspector.GetFrameId(f_id)).index()
            o_body = plant.GetBodyFromFrameId(inspector.GetFrameId(o_id)).index()
            if f_body in fingers and o_body in objects:
                out.append(Contact(fingers[f_body], objects[o_body], inspector.GetName(o_id), np.asarray(p)))
    return out


def contacts_between(station: Station, name_a: str, exclude_fingers: bool = True) -> set[str]:
    """Names of what object ``name_a`` touches ("table", other objects, "robot")."""
    results = station.diagram.GetOutputPort("contact_results").Eval(station.context)
    inspector = station.scene_graph.model_inspector()
    plant = station.plant
    objects = _object_of_body(station)
    ids = [(results.point_pair_contact_info(i).point_pair().id_A,
            results.point_pair_contact_info(i).point_pair().id_B)
           for i in range(results.num_point_pair_contacts())]
    ids += [(results.hydroelastic_contact_info(i).contact_surface().id_M(),
             results.hydroelastic_contact_info(i).contact_surface().id_N())
            for i in range(results.num_hydroelastic_contacts())]
    touched = set()
    for a, b in ids:
        bodies = [plant.GetBodyFromFrameId(inspector.GetFrameId(g)) for g in (a, b)]
        names = [objects.get(body.index()) or
                 ("robot" if body.model_instance() == station.world.panda else
                  plant.GetModelInstanceName(body.model_instance())) for body in bodies]
        if name_a in names:
            other = names[1] if names[0] == name_a else names[0]
            if not (exclude_fingers and other == "robot"):
                touched.add(other)
    return touched


def touched_parts(obj: dict, contacts: Sequence[Contact], rim: RigidTransform | None, lip_depth: float
                  ) -> set[str]:
    """Parts of the ground-truth object ``obj`` the ``contacts`` (on it) lie on: the part named in the
    collision piece's name (``<part>_collision_<i>``); an object without a "lip" part gets "lip" for
    non-handle contacts within ``lip_depth`` below its ``rim`` frame as it is now (None: no rim)."""
    part_names = sorted((p["name"] for p in obj.get("parts", [])), key=len, reverse=True)
    if "lip" in part_names:
        rim = None
    parts = set()
    for c in contacts:
        geometry = c.geometry.split("::")[-1].lower()
        part = next((p for p in part_names if p.lower() in geometry), None)
        if part is not None:
            parts.add(part)
        if rim is not None and part != "handle":
            depth = (rim.inverse() @ c.p_W)[2]  # along the rim frame's axis (mug axis)
            if -lip_depth <= depth <= 0.01:
                parts.add("lip")
        for p in part_names:  # "ear_left" etc. count as "ear"
            if p in parts and "_" in p:
                parts.add(p.split("_")[0])
    return parts
