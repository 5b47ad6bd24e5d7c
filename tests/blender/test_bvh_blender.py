"""The BVH reader against Blender's own BVH importer: the same joint positions on the CMU clips and a small file."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from test_bvh import CLIPS, SMALL, clip

from dragonfly_addon.core import sample, to_root
from dragonfly_addon.core.formats.bvh import read_bvh


def blender_heads(path: Path, frames: list[int]) -> dict[str, np.ndarray]:
    """World-space pose-bone heads (F, 3) per bone after Blender's BVH import (no axis conversion)."""
    bpy = pytest.importorskip("bpy")
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.import_anim.bvh(filepath=str(path), axis_forward="Y", axis_up="Z", global_scale=1.0, frame_start=1)
    armature = bpy.context.object
    scene = bpy.context.scene
    heads: dict[str, list] = {bone.name: [] for bone in armature.pose.bones}
    for frame in frames:
        scene.frame_set(frame + 1)
        for bone in armature.pose.bones:
            heads[bone.name].append(tuple(armature.matrix_world @ bone.head))
    bpy.ops.wm.read_factory_settings(use_empty=True)
    return {name: np.array(values) for name, values in heads.items()}


@pytest.mark.parametrize("name", [*sorted(CLIPS), "small"])
def test_joint_positions_agree_with_blender_importer(name, tmp_path):
    if name == "small":
        path = tmp_path / "small.bvh"
        path.write_text(SMALL)
        frames = [0, 1, 2]
    else:
        path = clip(name)
        frames = [0, 1, CLIPS[name] // 2, CLIPS[name] - 1]
    theirs = blender_heads(path, frames)
    model = read_bvh(path)
    skeleton, take = model.skeleton, model.takes[0]
    ours = to_root(sample(take, skeleton, np.array(frames) * take.metadata["frame_time"]), skeleton)[..., :3, 3]
    assert set(theirs) == set(skeleton.names)
    for j, bone in enumerate(skeleton.names):
        np.testing.assert_allclose(ours[:, j], theirs[bone], atol=1e-4, err_msg=bone)  # Blender works in float32
