"""File > Import / Export > DirectX (.x) in Blender: anim_test.x imports, plays as the core skins it, exports back."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from dragonfly_addon.core import final_poses, sample, skin, to_root
from dragonfly_addon.core.formats import directx_x as dx
from dragonfly_addon.io.directx_x import axis_rotation
from dragonfly_addon.operators import files as file_operators

ANIM_TEST = Path(__file__).resolve().parents[2] / ".." / "shared" / "assets" / "x" / "anim_test.x"
pytestmark = [pytest.mark.blender,
              pytest.mark.skipif(not ANIM_TEST.exists(), reason=f"test asset {ANIM_TEST} not present")]
TIMES = (0.0, 0.25, 0.5, 0.75, 1.0)


@pytest.fixture
def registered():
    bpy.ops.wm.read_factory_settings(use_empty=True)
    file_operators.register()
    yield bpy.context
    file_operators.unregister()


def core_corners(model, take, times) -> np.ndarray:
    """Skinned positions per triangle corner (N, T*3, 3): independent of vertex numbering."""
    pose = sample(take, model.skeleton, np.asarray(times))
    positions = skin(final_poses(to_root(pose, model.skeleton), model.skeleton), model.geometry)[0]
    return positions[:, model.geometry.indices.ravel()]


def evaluated_world_positions(obj, context) -> np.ndarray:
    evaluated = obj.evaluated_get(context.evaluated_depsgraph_get())
    mesh = evaluated.to_mesh()
    co = np.empty(3 * len(mesh.vertices), dtype=np.float32)
    mesh.vertices.foreach_get("co", co)
    evaluated.to_mesh_clear()
    world = np.array(obj.matrix_world, dtype=np.float64)
    return co.reshape(-1, 3).astype(np.float64) @ world[:3, :3].T + world[:3, 3]


def test_menu_entries_are_registered(registered):
    assert file_operators.menu_import_x in bpy.types.TOPBAR_MT_file_import._dyn_ui_initialize()
    assert file_operators.menu_export_x in bpy.types.TOPBAR_MT_file_export._dyn_ui_initialize()


def test_import_plays_like_the_core_and_exports_back(registered, tmp_path):
    context = registered
    assert bpy.ops.dragonfly.import_x(filepath=str(ANIM_TEST)) == {"FINISHED"}
    armatures = [o for o in bpy.data.objects if o.type == "ARMATURE"]
    meshes = [o for o in bpy.data.objects if o.type == "MESH"]
    assert len(armatures) == 1 and len(meshes) == 1
    armature, mesh_obj = armatures[0], meshes[0]
    core = dx.read_x(ANIM_TEST)
    assert [b.name for b in armature.data.bones] == core.skeleton.names
    assert any(m.type == "ARMATURE" and m.object == armature for m in mesh_obj.modifiers)

    # Blender plays what the core computes for the model turned Z-up (the operator's default axes)
    turned = dx.rotate_model(core, axis_rotation("-Z", "Y", to_blender=True))
    size = float(np.linalg.norm(np.ptp(turned.geometry.positions, axis=0)))
    fps = context.scene.render.fps / context.scene.render.fps_base
    frames = (1, 13)
    played = []
    for frame in frames:
        context.scene.frame_set(frame)
        played.append(evaluated_world_positions(mesh_obj, context))
    assert played[0].shape == turned.geometry.positions.shape
    pose = sample(turned.takes[0], turned.skeleton, np.array(frames) / fps)
    expected = skin(final_poses(to_root(pose, turned.skeleton), turned.skeleton), turned.geometry)[0]
    for k in range(len(frames)):
        assert np.abs(played[k] - expected[k]).max() <= 1e-4 * size
    assert np.abs(played[1] - played[0]).max() > 0.05 * size  # it moves

    # export through the operator and read the file back: the same model, up to float32 and re-keying
    context.view_layer.objects.active = armature
    out = tmp_path / "exported.x"
    assert bpy.ops.dragonfly.export_x(filepath=str(out)) == {"FINISHED"}
    again = dx.read_x(out, strict=True)
    assert again.skeleton.names == core.skeleton.names
    np.testing.assert_array_equal(again.skeleton.parents, core.skeleton.parents)
    # Blender keeps one rest per bone, the bind pose: bones whose file rest differs from their bind pose (joint2
    # by 0.026) come back with the bind pose as rest; the takes key them, so everything plays the same
    from dragonfly_addon.core.pose import bind_pose, rest_to_root
    same = np.abs(rest_to_root(core.skeleton) - bind_pose(core.skeleton)).max(axis=(1, 2)) < 1e-6
    assert [n for n, s in zip(core.skeleton.names, same) if not s] == ["joint2"]
    np.testing.assert_allclose(again.skeleton.rest_local()[same], core.skeleton.rest_local()[same], atol=1e-5)
    np.testing.assert_allclose(rest_to_root(again.skeleton), bind_pose(core.skeleton), atol=1e-4)
    np.testing.assert_allclose(again.skeleton.inverse_bind, core.skeleton.inverse_bind, atol=1e-4)
    g0, g1 = core.geometry, again.geometry
    assert g1.vertex_count == g0.vertex_count and g1.triangle_count == g0.triangle_count
    np.testing.assert_allclose(g1.positions[g1.indices], g0.positions[g0.indices], atol=1e-5)
    np.testing.assert_allclose(g1.normals[g1.indices], g0.normals[g0.indices], atol=1e-4)
    np.testing.assert_allclose(g1.uv0[g1.indices], g0.uv0[g0.indices], atol=1e-6)
    np.testing.assert_allclose(g1.normalized_weights().sum(1), g0.normalized_weights().sum(1), atol=1e-6)
    assert [t.name for t in again.takes] == [t.name for t in core.takes]
    assert again.takes[0].duration == pytest.approx(core.takes[0].duration)
    worst = np.abs(core_corners(again, again.takes[0], TIMES) - core_corners(core, core.takes[0], TIMES)).max()
    print(f"anim_test.x -> Blender -> .x: max skinned corner difference {worst:.3g} ({worst / size:.3g} of size)")
    assert worst <= 1e-4 * size


def test_import_reports_a_bad_file(registered, tmp_path):
    bad = tmp_path / "bad.x"
    bad.write_text("xof 0303txt 0032\nFrame A {\n")
    with pytest.raises(RuntimeError, match="line 2: unbalanced braces"):
        bpy.ops.dragonfly.import_x(filepath=str(bad))
    assert not bpy.data.objects


def test_export_needs_an_armature(registered):
    assert not bpy.ops.dragonfly.export_x.poll()


def test_files_dispatch_knows_x(registered, tmp_path):
    from dragonfly_addon.io import files

    armature = files.import_file(registered, ANIM_TEST)
    assert armature.type == "ARMATURE" and len(armature.data.bones) == 6
    out = tmp_path / "dispatched.x"
    files.export_file(registered, armature, out)
    assert dx.read_x(out).skeleton.names == [b.name for b in armature.data.bones]


def test_whole_addon_registers_the_menu_entries():
    import dragonfly_addon

    bpy.ops.wm.read_factory_settings(use_empty=True)
    dragonfly_addon.register()
    try:
        assert file_operators.menu_import_x in bpy.types.TOPBAR_MT_file_import._dyn_ui_initialize()
        assert hasattr(bpy.ops.dragonfly, "import_x") and hasattr(bpy.ops.dragonfly, "export_x")
    finally:
        dragonfly_addon.unregister()
    assert file_operators.menu_import_x not in bpy.types.TOPBAR_MT_file_import._dyn_ui_initialize()


def test_export_operator_writes_compressed_binary(registered, tmp_path):
    assert bpy.ops.dragonfly.import_x(filepath=str(ANIM_TEST)) == {"FINISHED"}
    registered.view_layer.objects.active = next(o for o in bpy.data.objects if o.type == "ARMATURE")
    out = tmp_path / "packed.x"
    assert bpy.ops.dragonfly.export_x(filepath=str(out), file_format="compressed_binary") == {"FINISHED"}
    assert out.read_bytes()[8:12] == b"bzip"
    assert dx.read_x(out, strict=True).skeleton.bone_count == 6
