"""Blender scene <-> core AnimatedModel, composing the entity bridges: an armature, the meshes it deforms, their
materials and its actions become one model (:func:`armature_to_model`), and a model becomes an armature, a skinned
mesh, materials and one action per take (:func:`model_to_scene`).

Everything is in the armature's object space; the rules of each entity are in :mod:`.armature`, :mod:`.mesh`,
:mod:`.material`, :mod:`.animation` (take -> action, slot rule) and :mod:`.animation_reader` (action -> take).
"""

from __future__ import annotations

import numpy as np

from ..core import AnimatedModel
from ..core.errors import DragonflyError
from ..core.transforms import SHEAR_TOLERANCE
from .animation import SLERP_TOLERANCE, armature_action_slot, take_to_action
from .animation_reader import action_to_take, armature_actions
from .armature import build_armature, skeleton_from_armature
from .blender_math import scene_fps, shear_and_scale
from .material import build_materials
from .mesh import build_mesh, deformed_meshes, geometry_from_meshes
from .report import ConversionReport

_MODEL_KINDS = ("objects", "armatures", "meshes", "materials", "actions", "images")


def _warn_scene(armature_obj, report: ConversionReport) -> None:
    """Warn about what of the armature's object and NLA the model does not carry."""
    world = np.array(armature_obj.matrix_world, dtype=np.float64)
    shear, non_uniform = shear_and_scale(world[:3, :3])
    if shear > SHEAR_TOLERANCE or non_uniform:
        report.warn(f"armature {armature_obj.name!r}: object transform has "
                    f"{'shear' if shear > SHEAR_TOLERANCE else 'non-uniform scale'}; the model is in armature object "
                    "space, so it is not part of the model")
    anim = armature_obj.animation_data
    if anim is not None and any(not track.mute and len(track.strips) for track in anim.nla_tracks):
        report.warn(f"armature {armature_obj.name!r}: NLA tracks are not converted (each action becomes one take "
                    "as if played alone)")


def armature_to_model(armature_obj, *, context=None, bake_tolerance: float = 1e-5, actions=None,
                      include_geometry: bool = True, reduce_baked: bool = True
                      ) -> tuple[AnimatedModel, ConversionReport]:
    """``armature_obj``, the meshes it deforms and its actions as one AnimatedModel (armature object space).

    ``actions``: the Actions to convert (default: every action animating this armature's bones, the assigned one
    first). Reads the scene only; nothing in the .blend changes (except a temporary frame change when baking
    constraints, restored afterwards). Raises DragonflyError naming the object when it cannot convert.
    """
    import bpy

    context = context if context is not None else bpy.context
    if armature_obj is None or armature_obj.type != "ARMATURE":
        kind = "nothing" if armature_obj is None else f"{armature_obj.name!r} ({armature_obj.type.lower()})"
        raise DragonflyError(f"expected an armature object, got {kind}")
    fps = scene_fps(context.scene)
    report = ConversionReport(fps=fps)
    if armature_obj.mode == "EDIT":
        armature_obj.update_from_editmode()
    _warn_scene(armature_obj, report)
    skeleton, _ = skeleton_from_armature(armature_obj)
    geometry, materials = None, []
    if include_geometry:
        meshes = deformed_meshes(armature_obj, context.scene, report)
        if not meshes:
            report.warn(f"armature {armature_obj.name!r} deforms no mesh: skeleton-only model")
        else:
            geometry, materials = geometry_from_meshes(armature_obj, meshes, skeleton, report)
    takes = []
    for action in (armature_actions(armature_obj) if actions is None else list(actions)):
        slot = armature_action_slot(armature_obj, action)
        if slot is None:
            report.skipped_actions.append(action.name)
            report.warn(f"action {action.name!r} has no slot for an object; skipped")
            continue
        take = action_to_take(armature_obj, action, skeleton, fps, bake_tolerance=bake_tolerance, slot=slot,
                              report=report, context=context, reduce_baked=reduce_baked)
        if not take.tracks:
            report.skipped_actions.append(action.name)
            report.warn(f"action {action.name!r} animates no bone of {armature_obj.name!r}; skipped")
            continue
        takes.append(take)
    model = AnimatedModel(skeleton=skeleton, geometry=geometry, materials=materials, takes=takes,
                          name=armature_obj.name)
    return model, report


def model_to_scene(context, model: AnimatedModel, *, name: str | None = None, collection=None,
                   warnings: list[str] | None = None, slerp_tolerance: float | None = SLERP_TOLERANCE):
    """Build ``model`` in Blender: armature, skinned mesh (vertex groups + Armature modifier), materials and one
    action per take (the first assigned through its slot, the others kept with a fake user). Returns the armature.

    On any failure every datablock created so far is removed, so the .blend is never left half-changed.
    """
    import bpy

    name = name or model.name or "Dragonfly"
    collection = collection if collection is not None else context.scene.collection
    warnings = warnings if warnings is not None else []
    fps = scene_fps(context.scene)
    before = {kind: set(getattr(bpy.data, kind)) for kind in _MODEL_KINDS}
    try:
        armature_obj, _ = build_armature(context, model, name, collection, warnings)
        materials = build_materials(model)
        if model.geometry is not None and model.geometry.vertex_count:
            build_mesh(context, model, armature_obj, f"{name}_mesh", collection, materials)
        anim = armature_obj.animation_data_create()
        for i, take in enumerate(model.takes):
            action = take_to_action(armature_obj, take, model.skeleton, fps, slerp_tolerance=slerp_tolerance)
            action.name = take.name
            if i == 0:
                anim.action = action
                anim.action_slot = armature_action_slot(armature_obj, action)
            else:
                action.use_fake_user = True
        context.view_layer.objects.active = armature_obj
    except Exception:
        for kind, old in before.items():
            collection_data = getattr(bpy.data, kind)
            for block in [b for b in collection_data if b not in old]:
                collection_data.remove(block)
        raise
    return armature_obj
