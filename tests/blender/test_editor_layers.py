"""After every edit Blender plays what the core plays: the evaluated mesh of real models against core skinning of
the adapter's playing take, at key-frames and sub-frames, for per-key edits and layered range edits.

The rule under test (issue 15): after an edit the edited bone's F-curves follow the core's sampling (slerp between
LINEAR rotation keys) within ``slerp_tolerance``, so Blender's playback, exporters and Armature modifier show the
motion the core and the ``.dfly`` file play; adding a key-frame between two keys then moves no vertex. The random
edits run on the glTF models' takes made LINEAR in Blender (mocap's interpolation; read back, some channels are
CUBICSPLINE) and on a clip of CMU's 131_01.bvh (its bones' heads and tails stand for the mesh); CesiumMan's own
CUBICSPLINE take gets a deterministic key edit, range edit and added key.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from blender_fixtures import ASSETS, core_positions, evaluated_positions, set_interpolation
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

CESIUM = ASSETS / "gltf" / "CesiumMan" / "CesiumMan.glb"
MOCAP = ASSETS / "bvh" / "131_01.bvh"
MODELS = [ASSETS / "gltf" / "CesiumMan" / "CesiumMan.glb", ASSETS / "gltf" / "RiggedFigure" / "RiggedFigure.glb",
          ASSETS / "gltf" / "RiggedSimple" / "RiggedSimple.glb", MOCAP]
TOLERANCE = 1e-5  # of the bounding-box diagonal


MOCAP_SECONDS = 1.5  # of the clip's 8 s at 120 fps: 180 keys on 31 bones keep an example to a few seconds


def clip(take, seconds: float):
    """The first ``seconds`` of ``take`` (keys at or before it), as a new take."""
    from dragonfly_addon.core import Channel, Take, Track

    tracks = []
    for track in take.tracks:
        channels = {}
        for kind, channel in track.channels():
            keep = channel.times <= take.start + seconds
            channels[kind] = Channel(channel.times[keep], channel.values[keep], channel.interpolation)
        tracks.append(Track(track.bone, **channels))
    return Take(take.name, tracks, take.start, seconds, take.loop, dict(take.metadata))


def _present(paths):
    return [p for p in paths if p.exists()]


def op(operator: str, /, **properties):
    """Run ``dragonfly.<name>`` as a script would (pushing its undo step)."""
    return getattr(bpy.ops.dragonfly, operator)("EXEC_DEFAULT", True, **properties)


class Scene:
    """One imported model being edited: its armature, the geometry for core skinning and the mesh mapping."""

    def __init__(self, path, *, linear: bool = False):
        import dragonfly_addon
        from dragonfly_addon.io import import_file
        from dragonfly_addon.io.editor_store import forget
        from dragonfly_addon.io.model import armature_to_model

        forget()
        bpy.ops.wm.read_factory_settings(use_empty=True)
        if not hasattr(bpy.types.Object, "dragonfly"):
            dragonfly_addon.register()
        self.context = bpy.context
        if path.suffix.lower() == ".bvh":  # mocap through the core reader (quaternion keys at every frame), cut short
            from dragonfly_addon.core.formats import read_model
            from dragonfly_addon.io.model import model_to_scene
            model = read_model(path)
            model.takes = [clip(take, MOCAP_SECONDS) for take in model.takes]
            self.name = model_to_scene(self.context, model).name
        else:
            self.name = import_file(self.context, path).name
        if linear:  # the issue's recipe: LINEAR keys at every frame
            set_interpolation(self.armature.animation_data.action, "LINEAR")
        self.context.view_layer.objects.active = self.armature
        self.model, self.report = armature_to_model(self.armature, context=self.context)
        if self.model.geometry is None:  # a skeleton-only clip (BVH): its bones' heads and tails are the "mesh"
            self.lengths = np.array([self.armature.data.bones[n].length for n in self.model.skeleton.names])
            positions = self._joints(np.eye(4)[None].repeat(self.model.skeleton.bone_count, 0)
                                     @ self._rest_matrices())
        else:
            positions = self.model.geometry.positions
        self.diagonal = float(np.linalg.norm(positions.max(0) - positions.min(0)))
        bpy.ops.ed.undo_push(message="imported")
        assert op("edit_begin") == {"FINISHED"}

    @property
    def armature(self):
        return bpy.data.objects[self.name]

    @property
    def adapter(self):
        from dragonfly_addon.io.editor_store import load_adapter
        return load_adapter(self.armature)

    @property
    def fps(self) -> float:
        return self.armature.dragonfly.fps

    def _rest_matrices(self) -> np.ndarray:
        return np.array([np.array(self.armature.data.bones[n].matrix_local) for n in self.model.skeleton.names])

    def _joints(self, matrices: np.ndarray) -> np.ndarray:
        """Heads and tails (2J, 3) of bones whose armature-space matrices are ``matrices`` (J, 4, 4)."""
        tails = matrices[:, :3, 3] + matrices[:, :3, 1] * self.lengths[:, None]
        return np.concatenate([matrices[:, :3, 3], tails])

    def blender_mesh(self, frame: float) -> np.ndarray:
        whole = math.floor(frame)
        self.context.scene.frame_set(whole, subframe=frame - whole)
        if self.model.geometry is None:
            pose = self.armature.pose.bones
            return self._joints(np.array([np.array(pose[n].matrix) for n in self.model.skeleton.names]))
        parts = [evaluated_positions(self.context, bpy.data.objects[name], self.armature)
                 for name in self.report.meshes]
        out = np.empty((self.model.geometry.vertex_count, 3))
        for m, blender in enumerate(parts):
            rows = self.report.vertex_object == m
            out[rows] = blender[self.report.vertex_source[rows]]
        return out

    def core_mesh(self, frame: float, take: str | None = None) -> np.ndarray:
        a = self.adapter
        playing = a.playing_take(take or a.active_take)
        if self.model.geometry is None:
            from dragonfly_addon.core import sample
            from dragonfly_addon.core.pose import local_matrices, to_root
            pose = sample(playing, self.model.skeleton, np.array([frame / self.fps]))
            return self._joints(to_root(local_matrices(pose), self.model.skeleton)[0])
        return core_positions(self.model, playing, frame / self.fps)

    def error(self, frames) -> tuple[float, float]:
        """Worst distance (relative to the bbox diagonal) between Blender and the core over ``frames``, and where."""
        worst, where = 0.0, None
        for frame in frames:
            e = float(np.linalg.norm(self.blender_mesh(frame) - self.core_mesh(frame), axis=1).max()) / self.diagonal
            if e > worst:
                worst, where = e, frame
        return worst, where


@pytest.fixture
def cesium():
    if not CESIUM.exists():
        pytest.skip(f"shared asset {CESIUM} not found")
    scene = Scene(CESIUM, linear=True)
    yield scene
    _reset()


def _reset():
    import dragonfly_addon
    from dragonfly_addon.io.editor_store import forget

    forget()
    if hasattr(bpy.types.Object, "dragonfly"):
        dragonfly_addon.unregister()
    bpy.ops.wm.read_factory_settings(use_empty=True)


def _skinned_bone(scene) -> str:
    """The bone with the most skinned vertices (an edit of it moves the mesh the most)."""
    g = scene.model.geometry
    counts = np.bincount(g.joints[g.weights > 0].reshape(-1), minlength=scene.model.skeleton.bone_count)
    return scene.model.skeleton.names[int(np.argmax(counts))]


def test_the_issue_recipe_blender_follows_the_core_between_keys(cesium):
    """Walk cycle, LINEAR keys at every frame; rotate a bone 30 degrees about X at frame 5: Blender's mesh at the
    sub-frames around the edit equals core skinning of the playing take, and a key added at 5.5 moves nothing."""
    scene = cesium
    take = scene.adapter.active_take
    bone = _skinned_bone(scene)
    t5 = float(scene.adapter.key_times(take)[5])
    assert op("rotate_bone", take=take, time=t5, bone=bone, rotation=(math.radians(30), 0.0, 0.0)) == {"FINISHED"}
    f5 = t5 * scene.fps
    frames = [f5 + d for d in (-1.0, -0.75, -0.5, -0.25, 0.0, 0.25, 0.5, 0.75, 1.0)]
    worst, where = scene.error(frames)
    assert worst <= TOLERANCE, f"Blender leaves the core's motion by {worst:.3g} of the diagonal at frame {where}"
    # adding a key-frame between two keys changes no evaluated vertex
    before = {f: scene.blender_mesh(f) for f in (f5 + 0.25, f5 + 0.5, f5 + 0.75)}
    assert op("add_keyframe", take=take, time=(f5 + 0.5) / scene.fps) == {"FINISHED"}
    for f, mesh in before.items():
        moved = float(np.linalg.norm(scene.blender_mesh(f) - mesh, axis=1).max()) / scene.diagonal
        assert moved <= TOLERANCE, f"adding a key moved a vertex by {moved:.3g} of the diagonal at frame {f}"


# --- random edits on real models ----------------------------------------------------------------------------------

_EDIT = st.fixed_dictionaries({
    "bone": st.floats(0.0, 0.999), "key": st.floats(0.0, 0.999), "kind": st.sampled_from(["rotate", "translate",
                                                                                          "scale"]),
    "angle": st.floats(-math.pi * 0.6, math.pi * 0.6), "axis": st.sampled_from([(1, 0, 0), (0, 1, 0), (0, 0, 1),
                                                                                (0.6, 0.0, 0.8)]),
    "amount": st.floats(-0.3, 0.3), "relative": st.booleans(), "range": st.sampled_from([None, (0.1, 0.4, 0.0),
                                                                                        (0.2, 0.5, 0.3)])})


def _apply_edit(scene, edit) -> None:
    """One random edit through the operators (a range edit when ``edit["range"]`` is set and layers exist)."""
    a = scene.adapter
    take = a.active_take
    bone = a.skeleton.names[int(edit["bone"] * a.skeleton.bone_count)]
    times = a.key_times(take)
    time = float(times[int(edit["key"] * len(times))])
    axis = np.array(edit["axis"], dtype=np.float64)
    extra = {}
    if edit["range"] is not None and RANGE_EDITS:
        start, end, falloff = edit["range"]
        span = times[-1] - times[0]
        extra = {"range_start": float(times[0] + start * span), "range_end": float(times[0] + end * span),
                 "falloff": float(falloff * span)}
    if edit["kind"] == "rotate":
        from dragonfly_addon.core.transforms import quat_to_euler
        half = edit["angle"] / 2
        quat = np.r_[axis / np.linalg.norm(axis) * math.sin(half), math.cos(half)]
        value = {"rotation": tuple(quat_to_euler(quat, "XYZ"))}
    elif edit["kind"] == "translate":
        size = scene.diagonal * edit["amount"] * 0.2
        value = {"translation": tuple(axis * size)}
    else:
        value = {"scale": tuple(1.0 + axis * edit["amount"])}
    result = op(f"{edit['kind']}_bone", take=take, time=time, bone=bone, relative=edit["relative"], **value, **extra)
    assert result == {"FINISHED"}


RANGE_EDITS = True  # the transform operators take range_start / range_end / falloff (layers)
RANDOM_EXAMPLES = 8  # per model; derandomised under CI, and enough to find the old add-key bug on CesiumMan


def _probe(scene, rng, count: int = 6) -> list[float]:
    take = scene.adapter.edit_take(scene.adapter.active_take)
    first, last = take.start * scene.fps, take.end * scene.fps
    keys = take.times[rng.integers(0, take.key_count, 3)] * scene.fps
    return sorted(set(keys.tolist() + rng.uniform(first, last, count).tolist()))


@pytest.mark.parametrize("path", _present(MODELS), ids=lambda p: p.stem)
@settings(max_examples=RANDOM_EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                               HealthCheck.too_slow])
@given(edits=st.lists(_EDIT, min_size=1, max_size=3), seed=st.integers(0, 2 ** 16))
def test_random_edits_blender_plays_the_core(path, edits, seed):
    scene = Scene(path, linear=True)  # mocap-like: LINEAR keys (CUBICSPLINE edits: see the module docstring)
    try:
        rng = np.random.default_rng(seed)
        for edit in edits:
            _apply_edit(scene, edit)
        for take in scene.adapter.take_names:
            assert scene.armature.animation_data.action.name == take
            worst, where = scene.error(_probe(scene, rng))
            assert worst <= TOLERANCE, f"{path.name} after {edits}: {worst:.3g} of the diagonal at frame {where}"
        # a key-frame added between two keys moves no vertex
        take = scene.adapter.edit_take(scene.adapter.active_take)
        # (with playing layers too: the new key keeps the layered pose, and what plays on either side of it), in
        # every channel: LINEAR, and CUBICSPLINE (Blender's component-wise LINEAR quaternions and Bezier curves read
        # back as Hermites with different in and out tangents at a key). The old failure: CesiumMan and RiggedFigure
        # after any range edit moved by 1.75e-3 and 2.26e-3 of the diagonal, because the layered take re-keyed the
        # CUBICSPLINE channels with central differences (averaging the kinks away); see ``_layered_keys``.
        if take.key_count >= 2:
            k = int(rng.integers(0, take.key_count - 1))
            t = float(take.times[k] + (take.times[k + 1] - take.times[k]) * rng.uniform(0.2, 0.8))
            frames = [t * scene.fps, (take.times[k] * 0.7 + t * 0.3) * scene.fps, (take.times[k + 1] * 0.5 + t * 0.5)
                      * scene.fps]
            before = [scene.blender_mesh(f) for f in frames]
            assert op("add_keyframe", take=take.name, time=t) == {"FINISHED"}
            for f, mesh in zip(frames, before):
                moved = float(np.linalg.norm(scene.blender_mesh(f) - mesh, axis=1).max()) / scene.diagonal
                assert moved <= TOLERANCE, f"{path.name}: adding a key at t={t} moved a vertex by {moved:.3g}"
    finally:
        _reset()


# --- layers through the operators -----------------------------------------------------------------------------

def _mesh_close(scene, frames) -> None:
    worst, where = scene.error(frames)
    assert worst <= TOLERANCE, f"Blender differs from the core by {worst:.3g} of the diagonal at frame {where}"


def test_layers_session_weight_mute_solo_apply_undo_reload(cesium, tmp_path):
    scene = cesium
    a = scene.adapter
    take = a.active_take
    times = a.key_times(take)
    bone = _skinned_bone(scene)
    frames = np.linspace(times[0], times[-1], 23) * scene.fps
    base = {f: scene.core_mesh(f) for f in frames}
    assert op("rotate_bone", take=take, time=float(times[20]), bone=bone, rotation=(0.5, 0.0, 0.2),
              range_start=float(times[10]), range_end=float(times[30]), falloff=0.2) == {"FINISHED"}
    assert [layer.name for layer in scene.adapter.layers(take)] == ["Layer"]
    item = scene.armature.dragonfly.takes[take]
    assert [entry.name for entry in item.layers] == ["Layer"] and item.layers[0].keys == 1
    _mesh_close(scene, frames)
    moved = max(float(np.linalg.norm(scene.core_mesh(f) - base[f], axis=1).max()) for f in frames)
    assert moved > 100 * TOLERANCE * scene.diagonal  # the edit shows
    assert op("add_layer", take=take, name="Lift") == {"FINISHED"}
    root = scene.adapter.skeleton.names[0]
    assert op("translate_bone", take=take, time=float(times[5]), bone=root, translation=(0.0, 0.0, 0.1),
              range_start=float(times[0]), range_end=float(times[-1])) == {"FINISHED"}
    _mesh_close(scene, frames)
    assert op("set_layer", take=take, layer="Lift", weight=0.5) == {"FINISHED"}
    _mesh_close(scene, frames)
    assert op("set_layer", take=take, layer="Layer", solo=True) == {"FINISHED"}
    solo = {f: scene.core_mesh(f) for f in frames}
    _mesh_close(scene, frames)
    # the list's mute toggle edits the adapter too
    scene.armature.dragonfly.takes[take].layers["Layer"].mute = True
    assert scene.adapter.layers(take)[0].mute
    bpy.ops.ed.undo_push(message="mute")
    _mesh_close(scene, frames[::4])
    bpy.ops.ed.undo()
    assert not scene.adapter.layers(take)[0].mute and scene.adapter.layers(take)[0].solo
    bpy.ops.ed.redo()
    assert scene.adapter.layers(take)[0].mute
    bpy.ops.ed.undo()
    # save and reload keep the layers
    path = tmp_path / "layers.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    from dragonfly_addon.io.editor_store import forget
    forget()
    bpy.ops.wm.open_mainfile(filepath=str(path))
    scene.context = bpy.context
    layers = scene.adapter.layers(take)
    assert [(x.name, x.weight, x.solo, x.mute) for x in layers] == [("Layer", 1.0, True, False),
                                                                     ("Lift", 0.5, False, False)]
    assert all(np.allclose(scene.core_mesh(f), solo[f]) for f in frames[::4])
    _mesh_close(scene, frames[::4])
    # apply bakes the layer into the take: what plays does not change at the key-frames
    assert op("set_layer", take=take, layer="Layer", solo=False) == {"FINISHED"}
    keys = times[::7] * scene.fps
    playing = {f: scene.core_mesh(f) for f in keys}
    assert op("apply_layer", take=take, layer="Layer") == {"FINISHED"}
    assert [x.name for x in scene.adapter.layers(take)] == ["Lift"]
    assert all(float(np.linalg.norm(scene.core_mesh(f) - playing[f], axis=1).max()) <= TOLERANCE * scene.diagonal
               for f in keys)
    _mesh_close(scene, keys)
    assert op("delete_layer", take=take, layer="Lift") == {"FINISHED"}
    assert scene.adapter.layers(take) == [] and len(scene.armature.dragonfly.takes[take].layers) == 0
    with pytest.raises(RuntimeError, match="no layer called 'Nope'"):
        op("delete_layer", take=take, layer="Nope")


def test_cubicspline_take_edits_and_add_key_blender_plays_the_core():
    """CesiumMan's own CUBICSPLINE take (not made LINEAR): a key edit, a range edit with falloff in a layer, then a
    key added inside the falloff; Blender's mesh equals core skinning at key-frames and sub-frames throughout, and
    the added key moves no vertex."""
    if not CESIUM.exists():
        pytest.skip(f"shared asset {CESIUM} not found")
    scene = Scene(CESIUM)
    try:
        a = scene.adapter
        take = a.active_take
        from dragonfly_addon.core import Interpolation
        assert any(ch.interpolation == Interpolation.CUBICSPLINE for tr in a.original_take(take).tracks
                   for _, ch in tr.channels())
        times = a.key_times(take)
        bone = _skinned_bone(scene)
        frames = sorted(set((np.linspace(times[0], times[-1], 17) * scene.fps).tolist()
                            + (times[[3, 8, 12]] * scene.fps + 0.37).tolist()))
        assert op("rotate_bone", take=take, time=float(times[8]), bone=bone, rotation=(0.4, 0.1, 0.0)) == {"FINISHED"}
        _mesh_close(scene, frames)
        assert op("rotate_bone", take=take, time=float(times[12]), bone=bone, rotation=(0.0, 0.0, 0.3),
                  range_start=float(times[10]), range_end=float(times[15]), falloff=float(times[3] - times[0]))\
            == {"FINISHED"}
        _mesh_close(scene, frames)
        t = float(times[8] * 0.4 + times[9] * 0.6)  # inside the falloff before the range
        probe = [t * scene.fps, (times[8] * 0.8 + t * 0.2) * scene.fps, (times[9] * 0.5 + t * 0.5) * scene.fps]
        before = [scene.blender_mesh(f) for f in probe]
        assert op("add_keyframe", take=take, time=t) == {"FINISHED"}
        for f, mesh in zip(probe, before):
            moved = float(np.linalg.norm(scene.blender_mesh(f) - mesh, axis=1).max()) / scene.diagonal
            assert moved <= TOLERANCE, f"adding a key at t={t} moved a vertex by {moved:.3g} at frame {f}"
        _mesh_close(scene, frames + probe)
    finally:
        _reset()


def test_an_exported_edited_model_reopens_in_the_editor_with_its_layers(cesium, tmp_path):
    """File > Export .dfly of an armature being edited keeps its layers; File > Import opens them in the editor."""
    from dragonfly_addon.core import load

    scene = cesium
    a = scene.adapter
    take = a.active_take
    times = a.key_times(take)
    bone = _skinned_bone(scene)
    assert op("rotate_bone", take=take, time=float(times[20]), bone=bone, rotation=(0.5, 0.0, 0.2),
              range_start=float(times[10]), range_end=float(times[30]), falloff=0.2) == {"FINISHED"}
    assert op("add_layer", take=take, name="Lift") == {"FINISHED"}
    root = scene.adapter.skeleton.names[0]
    assert op("translate_bone", take=take, time=float(times[5]), bone=root, translation=(0.0, 0.0, 0.1),
              range_start=float(times[0]), range_end=float(times[-1])) == {"FINISHED"}
    assert op("set_layer", take=take, layer="Lift", weight=0.5) == {"FINISHED"}
    frames = np.linspace(times[0], times[-1], 13) * scene.fps
    edited = {f: scene.core_mesh(f) for f in frames}
    path = tmp_path / "edited.dfly"
    assert bpy.ops.dragonfly.export_dfly(filepath=str(path)) == {"FINISHED"}
    stored = load(path).takes[0].layers
    assert [layer.name for layer in stored.layers] == ["Layer", "Lift"] and stored.active == 1
    again = Scene.__new__(Scene)  # the file imported into an empty scene, as a user would
    import dragonfly_addon
    from dragonfly_addon.io.editor_store import forget
    from dragonfly_addon.io.model import armature_to_model
    forget()
    bpy.ops.wm.read_factory_settings(use_empty=True)
    if not hasattr(bpy.types.Object, "dragonfly"):
        dragonfly_addon.register()
    again.context = bpy.context
    assert bpy.ops.dragonfly.import_dfly(filepath=str(path)) == {"FINISHED"}
    again.name = next(o.name for o in bpy.data.objects if o.type == "ARMATURE")
    again.model, again.report = armature_to_model(again.armature, context=again.context)
    again.diagonal = scene.diagonal
    assert again.armature.dragonfly.editing
    layers = again.adapter.layers(take)
    assert [(x.name, x.weight) for x in layers] == [("Layer", 1.0), ("Lift", 0.5)]
    assert [entry.name for entry in again.armature.dragonfly.takes[take].layers] == ["Layer", "Lift"]
    for f in frames:  # the reopened editor plays the edit, and Blender plays the core
        assert float(np.linalg.norm(again.core_mesh(f) - edited[f], axis=1).max()) <= TOLERANCE * scene.diagonal
    _mesh_close(again, frames)
    # the layers are live: muting one changes what plays
    assert op("set_layer", take=take, layer="Lift", mute=True) == {"FINISHED"}
    _mesh_close(again, frames[::3])


def test_a_key_added_in_a_cubicspline_channel_moves_nothing_in_blender():
    """The random test's smallest failing case, fixed: RiggedFigure (LINEAR quaternion segments read back as
    CUBICSPLINE), a 0-angle rotate, then a key added inside a cubic segment: no evaluated vertex moves."""
    from dragonfly_addon.core import Interpolation

    path = ASSETS / "gltf" / "RiggedFigure" / "RiggedFigure.glb"
    if not path.exists():
        pytest.skip(f"shared asset {path} not found")
    scene = Scene(path, linear=True)
    try:
        take = scene.adapter.edit_take(scene.adapter.active_take)
        cubic = np.flatnonzero(take.animated[:, 1] & (take.interpolation[:, 1] == int(Interpolation.CUBICSPLINE)))
        assert len(cubic), "the case needs a CUBICSPLINE rotation channel"
        bone = scene.adapter.skeleton.names[int(cubic[0])]
        k = int(np.argmax(np.diff(take.times)))  # the longest segment
        assert op("rotate_bone", take=take.name, time=float(take.times[k]), bone=bone, rotation=(0.0, 0.0, 0.0)) \
            == {"FINISHED"}
        t = float(take.times[k] * 0.6 + take.times[k + 1] * 0.4)
        frames = np.linspace(take.times[max(0, k - 1)], take.times[min(k + 2, take.key_count - 1)], 9) * scene.fps
        before = [scene.blender_mesh(f) for f in frames]
        assert op("add_keyframe", take=take.name, time=t) == {"FINISHED"}
        for f, mesh in zip(frames, before):
            moved = float(np.linalg.norm(scene.blender_mesh(f) - mesh, axis=1).max()) / scene.diagonal
            assert moved <= TOLERANCE, f"adding a key at t={t} moved a vertex by {moved:.3g} at frame {f}"
        _mesh_close(scene, frames)
    finally:
        _reset()


def _curve_keys(armature, bone: str) -> list:
    """(data path, index, keys (N, 2)) of ``bone``'s F-curves in the armature's action."""
    from dragonfly_addon.io.animation import armature_channelbag

    bag = armature_channelbag(armature, armature.animation_data.action)
    out = []
    for fc in bag.fcurves:
        if fc.data_path.startswith(f'pose.bones["{bone}"]'):
            keys = np.empty(2 * len(fc.keyframe_points))
            fc.keyframe_points.foreach_get("co", keys)
            out.append((fc.data_path, fc.array_index, keys.reshape(-1, 2)))
    return sorted(out, key=lambda x: (x[0], x[1]))


def _middle_keys(armature, bone: str) -> list:
    """The middle key of each of ``bone``'s F-curves (read afresh: a rewrite frees the old points)."""
    from dragonfly_addon.io.animation import armature_channelbag

    bag = armature_channelbag(armature, armature.animation_data.action)
    return [fc.keyframe_points[len(fc.keyframe_points) // 2] for fc in bag.fcurves
            if fc.data_path.startswith(f'pose.bones["{bone}"]')]


def test_a_range_edit_of_another_bone_rewrites_only_that_bone(cesium):
    """Two bones edited over the same range in one layer: the second edit leaves the first bone's curves as they
    were (only the edited bone is rewritten); a new range then moves both, and Blender plays the core throughout."""
    scene = cesium
    a = scene.adapter
    take = a.active_take
    times = a.key_times(take)
    names = a.skeleton.names
    first, second = _skinned_bone(scene), next(n for n in names[1:] if n != _skinned_bone(scene))
    span = {"range_start": float(times[10]), "range_end": float(times[30]), "falloff": 0.2}
    frames = sorted(set((np.linspace(times[0], times[-1], 19) * scene.fps).tolist()))
    assert op("rotate_bone", take=take, time=float(times[20]), bone=first, rotation=(0.5, 0.0, 0.2), **span) \
        == {"FINISHED"}
    kept = _curve_keys(scene.armature, first)
    for point in _middle_keys(scene.armature, first):  # a rewrite (clear + add) loses this flag (never written)
        point.easing = "EASE_IN"
    assert op("rotate_bone", take=take, time=float(times[20]), bone=second, rotation=(0.0, 0.4, 0.0), **span) \
        == {"FINISHED"}
    again = _curve_keys(scene.armature, first)
    assert [(p, i) for p, i, _ in again] == [(p, i) for p, i, _ in kept]
    assert all(np.array_equal(x[2], y[2]) for x, y in zip(kept, again))
    assert all(p.easing == "EASE_IN" for p in _middle_keys(scene.armature, first)), "the first bone was rewritten"
    _mesh_close(scene, frames)
    span["range_end"] = float(times[35])  # a new range changes what plays for both bones
    assert op("rotate_bone", take=take, time=float(times[20]), bone=second, rotation=(0.0, 0.4, 0.0), **span) \
        == {"FINISHED"}
    assert not all(np.array_equal(x[2], y[2]) for x, y in zip(kept, _curve_keys(scene.armature, first)))
    _mesh_close(scene, frames)
