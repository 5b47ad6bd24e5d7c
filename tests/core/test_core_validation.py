"""One test per rejected input: every validation rule refuses with a DragonflyError naming the culprit."""

from __future__ import annotations

import numpy as np
import pytest

from dragonfly_addon.core import (
    AnimatedModel,
    BoneOverride,
    Channel,
    DragonflyError,
    DragonflyValidationError,
    Geometry,
    Interpolation,
    LocalPose,
    Material,
    Skeleton,
    Take,
    Track,
    blend,
    bounding_sphere,
    compile_take,
    reorder_parent_first,
    skin,
    to_root,
)
from dragonfly_addon.core.transforms import check_shape, euler_to_quat

NO_TRIANGLES = np.zeros((0, 3), dtype=np.int64)
NAMES = ["root", "spine", "head"]


def refuses(match: str):
    return pytest.raises(DragonflyValidationError, match=match)


def skeleton(**kw) -> Skeleton:
    return Skeleton(NAMES, np.array([-1, 0, 1]), **kw)


def channel(times=(0.0, 1.0), width=3, **kw) -> Channel:
    return Channel(np.array(times), np.ones((len(times), width)), **kw)


def geometry(**kw) -> Geometry:
    args = {"positions": np.zeros((3, 3)), "indices": np.array([[0, 1, 2]])}
    args.update(kw)
    return Geometry(**args)


def test_errors_are_value_errors():
    assert issubclass(DragonflyValidationError, DragonflyError) and issubclass(DragonflyError, ValueError)


# --- Skeleton -------------------------------------------------------------------------------------------------------

def test_skeleton_parents_of_the_wrong_length():
    with refuses(r"parents: expected \(3,\) for 3 bones, got \(2,\)"):
        Skeleton(NAMES, np.array([-1, 0]))


def test_skeleton_parents_not_integers():
    with refuses("parents: expected integers, got float64"):
        Skeleton(NAMES, np.array([-1.0, 0.0, 1.0]))


def test_skeleton_empty_name():
    with refuses("bone #1 has an empty name"):
        Skeleton(["root", "", "head"], np.array([-1, 0, 1]))


def test_skeleton_duplicate_names():
    with refuses(r"duplicate bone name 'spine' \(bones #1 and #2\)"):
        Skeleton(["root", "spine", "spine"], np.array([-1, 0, 1]))


def test_skeleton_parent_out_of_range():
    with refuses(r"bone 'head': parent index 7 out of range \[-1, 3\)"):
        Skeleton(NAMES, np.array([-1, 0, 7]))
    with refuses(r"bone 'spine': parent index -2 out of range"):
        Skeleton(NAMES, np.array([-1, -2, 1]))


def test_skeleton_bone_its_own_parent():
    with refuses(r"bone 'spine' is its own parent \(a cycle\)"):
        Skeleton(NAMES, np.array([-1, 1, 1]))


def test_skeleton_child_before_parent_points_to_the_reorder_function():
    with refuses(r"bone 'spine' \(#1\) is listed before its parent 'head' \(#2\); use reorder_parent_first"):
        Skeleton(NAMES, np.array([-1, 2, 0]))


def test_skeleton_cycle_is_refused_by_the_reorder():
    with refuses("bones 'spine', 'head' form a cycle"):
        Skeleton.from_unordered(NAMES, np.array([-1, 2, 1]))
    with refuses("bones #0, #1 form a cycle"):
        reorder_parent_first([1, 0, -1])


def test_reorder_parent_out_of_range():
    with refuses(r"bone 'head': parent index 5 out of range"):
        reorder_parent_first([-1, 0, 5], NAMES)


def test_skeleton_rest_array_of_the_wrong_shape():
    with refuses(r"rest_translations: expected \(3, 3\) for 3 bones, got \(2, 3\)"):
        skeleton(rest_translations=np.zeros((2, 3)))
    with refuses(r"rest_rotations: expected \(\.\.\., 4\), got \(3, 3\)"):
        skeleton(rest_rotations=np.zeros((3, 3)))


def test_skeleton_non_finite_rest_transform():
    translations = np.zeros((3, 3))
    translations[2, 1] = np.nan
    with refuses("bone 'head': rest_translations is not finite"):
        skeleton(rest_translations=translations)


def test_skeleton_rest_rotation_not_unit():
    rotations = np.tile([0, 0, 0, 1.0], (3, 1))
    rotations[1] = [0, 0, 0, 2.0]
    with refuses("bone 'spine': rest rotation is not a unit quaternion"):
        skeleton(rest_rotations=rotations)


def test_skeleton_zero_rest_scale_is_singular():
    scales = np.ones((3, 3))
    scales[2, 0] = 0.0
    with refuses("bone 'head': rest scale .* is zero on an axis"):
        skeleton(rest_scales=scales)


def test_skeleton_singular_inverse_bind():
    inverse_bind = np.tile(np.eye(4), (3, 1, 1))
    inverse_bind[1, 2, 2] = 0.0
    with refuses("bone 'spine': inverse bind matrix is singular"):
        skeleton(inverse_bind=inverse_bind)


def test_skeleton_inverse_bind_not_affine():
    inverse_bind = np.tile(np.eye(4), (3, 1, 1))
    inverse_bind[0, 3, 0] = 0.5
    with refuses("bone 'root': inverse bind matrix is not affine"):
        skeleton(inverse_bind=inverse_bind)


def test_skeleton_non_finite_inverse_bind():
    inverse_bind = np.tile(np.eye(4), (3, 1, 1))
    inverse_bind[2, 0, 3] = np.inf
    with refuses("bone 'head': inverse_bind is not finite"):
        skeleton(inverse_bind=inverse_bind)


def test_unknown_bone_name():
    with refuses("unknown bone 'tail'"):
        skeleton().index("tail")


# --- Channel / Track / Take -----------------------------------------------------------------------------------------

def test_channel_without_keys():
    with refuses("bone 'spine' translation: times must be a non-empty 1-D array"):
        Track("spine", translation=Channel(np.zeros(0), np.zeros((0, 3))))


def test_channel_non_finite_time():
    with refuses(r"bone 'spine' translation: key #1 has a non-finite time nan"):
        Track("spine", translation=channel(times=(0.0, np.nan)))


def test_channel_times_not_strictly_increasing_names_the_key():
    with refuses(r"bone 'head' rotation: key times must be strictly increasing; key #2 at t=0.5s follows t=1s"):
        Track("head", rotation=channel(times=(0.0, 1.0, 0.5), width=4))
    with refuses("key #1 at t=1s follows t=1s"):
        Track("head", scale=channel(times=(1.0, 1.0)))


def test_channel_values_of_the_wrong_width():
    with refuses(r"bone 'head' rotation: values expected \(2, 4\), got \(2, 3\)"):
        Track("head", rotation=channel(width=3))


def test_channel_non_finite_value():
    values = np.ones((2, 3))
    values[1, 2] = np.inf
    with refuses("bone 'root' scale: values of key #1 is not finite"):
        Track("root", scale=Channel(np.array([0.0, 1.0]), values))


def test_channel_zero_quaternion_names_the_key_time():
    values = np.array([[0, 0, 0, 1.0], [0, 0, 0, 0]])
    with refuses(r"bone 'spine' rotation: rotation key at t=0.25s is a zero quaternion"):
        Track("spine", rotation=Channel(np.array([0.0, 0.25]), values))


def test_cubic_spline_without_tangents():
    with refuses("bone 'spine' translation: CUBICSPLINE needs in_tangents and out_tangents"):
        Track("spine", translation=channel(interpolation=Interpolation.CUBICSPLINE))


def test_cubic_spline_tangents_of_the_wrong_shape():
    with refuses(r"bone 'spine' translation: out_tangents expected \(2, 3\), got \(3, 3\)"):
        Track("spine", translation=channel(interpolation=Interpolation.CUBICSPLINE, in_tangents=np.zeros((2, 3)),
                                           out_tangents=np.zeros((3, 3))))


def test_unknown_interpolation():
    with pytest.raises(ValueError, match="7"):
        Track("spine", translation=channel(interpolation=7))


def _bulk_cases():
    rng = np.random.default_rng(3)
    shared = np.array([0.0, 0.5, 1.0])
    cases = []
    for k in range(6):
        width = 4 if k % 2 else 3
        times = shared if k < 4 else np.sort(rng.random(4)) + k
        values = rng.normal(size=(len(times), width))
        if k == 5:
            values[1] = values[1] / np.linalg.norm(values[1])  # one unit key among non-unit ones
        if k == 3:  # cubic rotation: never normalised
            cases.append((Channel(times, values, Interpolation.CUBICSPLINE, values * 2, values * 3), width, k))
        else:
            cases.append((Channel(times, values, Interpolation.STEP if k == 2 else Interpolation.LINEAR), width, k))
    return cases


def test_validate_channels_in_bulk_equals_one_by_one():
    from dragonfly_addon.core.animation import validate_channels
    bulk, each = _bulk_cases(), _bulk_cases()
    validate_channels([(c, w, f"c{k}", w == 4) for c, w, k in bulk])
    for (a, w, k), (b, _, _) in zip(bulk, each):
        b.validate(w, f"c{k}", is_rotation=w == 4)
        for name in ("times", "values", "in_tangents", "out_tangents"):
            x, y = getattr(a, name), getattr(b, name)
            assert (x is None and y is None) or np.array_equal(x, y), (k, name)
    assert bulk[0][0].times is bulk[1][0].times  # shared key times stay one array
    assert np.allclose(np.linalg.norm(bulk[1][0].values, axis=1), 1.0)
    assert not np.allclose(np.linalg.norm(bulk[3][0].values, axis=1), 1.0)  # cubic keys kept as they are


@pytest.mark.parametrize("spoil, message", [
    (lambda c: setattr(c, "times", np.array([0.0, 1.0, 1.0])), r"c1: key times must be strictly increasing; key #2"),
    (lambda c: c.values.__setitem__((2, 1), np.nan), "c1: values of key #2 is not finite"),
    (lambda c: setattr(c, "values", np.zeros((3, 4))), "c1: rotation key at t=0s is a zero quaternion"),
    (lambda c: setattr(c, "values", np.zeros((3, 3))), r"c1: values expected \(3, 4\), got \(3, 3\)"),
])
def test_validate_channels_in_bulk_gives_the_channels_own_error(spoil, message):
    from dragonfly_addon.core.animation import validate_channels
    cases = _bulk_cases()
    spoil(cases[1][0])
    with refuses(message):
        validate_channels([(c, w, f"c{k}", w == 4) for c, w, k in cases])


def test_a_validated_channel_is_checked_again_when_a_field_is_set():
    ok = channel(times=(0.0, 1.0))
    Track("spine", translation=ok)
    Track("spine", translation=ok)  # already checked: the same arrays pass at once
    ok.values = np.full((2, 3), np.nan)
    with refuses("bone 'spine' translation: values of key #0 is not finite"):
        Track("spine", translation=ok)


def test_track_without_a_bone_name():
    with refuses("track bone must be a non-empty name, got ''"):
        Track("")


def test_track_channel_of_the_wrong_type():
    with refuses("track 'head': rotation must be a Channel"):
        Track("head", rotation=np.zeros((2, 4)))


def test_take_without_a_name():
    with refuses("take name must be a non-empty string"):
        Take("")


def test_take_with_something_else_than_tracks():
    with refuses("take 'walk': tracks must be Track objects"):
        Take("walk", [Track("root"), "spine"])


def test_take_with_two_tracks_for_one_bone():
    with refuses("take 'walk': bone 'spine' has two tracks"):
        Take("walk", [Track("spine"), Track("spine")])


def test_take_non_finite_start():
    with refuses("take 'walk': start nan is not finite"):
        Take("walk", start=float("nan"))


def test_take_negative_duration():
    with refuses(r"take 'walk': duration -1.0 must be finite and >= 0"):
        Take("walk", duration=-1.0)


def test_take_track_for_an_unknown_bone_when_sampled():
    take = Take("walk", [Track("tail", translation=channel())])
    with refuses("take 'walk': track for unknown bone 'tail'"):
        compile_take(take, skeleton())


# --- Geometry / Material / AnimatedModel ----------------------------------------------------------------------------

def test_geometry_positions_required_and_shaped():
    with refuses("geometry: positions is required"):
        Geometry(None, NO_TRIANGLES)
    with refuses(r"geometry: positions expected \(N, 3\), got \(3, 2\)"):
        geometry(positions=np.zeros((3, 2)))


def test_geometry_non_finite_position_names_the_vertex():
    positions = np.zeros((3, 3))
    positions[2, 0] = np.nan
    with refuses("geometry: positions of vertex 2 is not finite"):
        geometry(positions=positions)


def test_geometry_triangle_index_out_of_range():
    with refuses(r"geometry: triangle 1 has vertex index out of range \[0, 3\)"):
        geometry(indices=np.array([[0, 1, 2], [0, 1, 3]]))


def test_geometry_triangle_indices_not_integers():
    with refuses("geometry: indices must be integers"):
        geometry(indices=np.array([[0.0, 1.0, 2.0]]))


def test_geometry_normals_with_a_different_vertex_count():
    with refuses("geometry: normals has 2 rows for 3 vertices"):
        geometry(normals=np.zeros((2, 3)))


def test_geometry_uv_of_the_wrong_width():
    with refuses(r"geometry: uv1 expected \(N, 2\), got \(3, 3\)"):
        geometry(uv1=np.zeros((3, 3)))


def test_geometry_joints_without_weights():
    with refuses("geometry: joints and weights must be given together"):
        geometry(joints=np.zeros((3, 4), dtype=int))


def test_geometry_joints_not_integers():
    with refuses("geometry: joints must be integers"):
        geometry(joints=np.zeros((3, 4)), weights=np.zeros((3, 4)))


def test_geometry_negative_weight_names_the_vertex():
    weights = np.zeros((3, 4))
    weights[1, 2] = -0.1
    with refuses("geometry: vertex 1 has a negative weight"):
        geometry(joints=np.zeros((3, 4), dtype=int), weights=weights)


def test_geometry_extra_influences_shape_and_pairing():
    base = {"joints": np.zeros((3, 4), dtype=int), "weights": np.ones((3, 4))}
    with refuses(r"geometry: extra_joints expected \(V, 4k\), got \(3, 3\)"):
        geometry(extra_joints=np.zeros((3, 3), dtype=int), extra_weights=np.zeros((3, 3)), **base)
    with refuses("geometry: extra_joints and extra_weights must be given together"):
        geometry(extra_joints=np.zeros((3, 4), dtype=int), **base)
    weights = np.zeros((3, 4))
    weights[2, 0] = -1
    with refuses("geometry: vertex 2 has a negative extra_weight"):
        geometry(extra_joints=np.zeros((3, 4), dtype=int), extra_weights=weights, **base)


def test_geometry_material_indices():
    with refuses(r"geometry: material_indices expected \(3,\), got \(2,\)"):
        geometry(material_indices=np.zeros(2, dtype=int))
    with refuses("geometry: material_indices must be integers"):
        geometry(material_indices=np.zeros(3))


def test_material_colours_and_power():
    with refuses("material 'skin': ambient must be 3 finite numbers"):
        Material("skin", ambient=(1.0, 0.0))
    with refuses("material 'skin': diffuse must be 4 finite numbers"):
        Material("skin", diffuse=(1.0, np.nan, 0.0, 1.0))
    with refuses("material 'skin': specular_power is not finite"):
        Material("skin", specular_power=float("inf"))
    assert Material("ok", diffuse=(1, 0, 0)).diffuse == (1.0, 0.0, 0.0, 1.0)


def test_model_skeleton_must_be_a_skeleton():
    with refuses("model: skeleton must be a Skeleton"):
        AnimatedModel(skeleton=None)


def test_model_vertex_referring_to_a_missing_bone():
    g = geometry(joints=np.array([[0, 0, 0, 0], [0, 5, 0, 0], [0, 0, 0, 0]]), weights=np.ones((3, 4)))
    with refuses(r"model 'dragonfly': vertex 1 refers to bone index \[0, 5, 0, 0\] outside the skeleton's 3 bones"):
        AnimatedModel(skeleton(), g, name="dragonfly")


def test_model_vertex_using_a_missing_material():
    g = geometry(material_indices=np.array([0, 2, 0]))
    with refuses("model 'dragonfly': vertex 1 uses material 2 but there are 1 materials"):
        AnimatedModel(skeleton(), g, [Material()], name="dragonfly")


def test_model_negative_material_index():
    with refuses("model 'dragonfly': negative material index"):
        AnimatedModel(skeleton(), geometry(material_indices=np.array([0, -1, 0])), name="dragonfly")


def test_model_duplicate_take_names():
    with refuses("model 'dragonfly': duplicate take name 'fly'"):
        AnimatedModel(skeleton(), takes=[Take("fly"), Take("fly")], name="dragonfly")


def test_model_take_animating_an_unknown_bone():
    with refuses("model 'dragonfly': take 'fly' has a track for unknown bone 'wing'"):
        AnimatedModel(skeleton(), takes=[Take("fly", [Track("wing")])], name="dragonfly")


def test_model_unknown_take_lists_the_takes():
    model = AnimatedModel(skeleton(), takes=[Take("fly"), Take("land")])
    with refuses("unknown take 'swim'; the model has 'fly', 'land'"):
        model.take("swim")


# --- jobs -----------------------------------------------------------------------------------------------------------

def test_skin_palette_of_the_wrong_shape():
    with refuses(r"skin: palette expected \(\.\.\., J, 4, 4\), got \(3, 3, 4\)"):
        skin(np.zeros((3, 3, 4)), geometry())


def test_skin_joint_out_of_range_of_the_palette():
    g = geometry(joints=np.array([[0, 0, 0, 0], [0, 4, 0, 0], [0, 0, 0, 0]]), weights=np.ones((3, 4)))
    with refuses("skin: joint index 4 out of range for a palette of 3 bones"):
        skin(np.tile(np.eye(4), (3, 1, 1)), g)


def test_skin_unknown_method():
    with refuses("skin: unknown method 'spline'"):
        skin(np.tile(np.eye(4), (3, 1, 1)), geometry(), method="spline")


def test_skin_without_positions_or_influences():
    with refuses("skin: no positions"):
        skin(np.tile(np.eye(4), (3, 1, 1)))
    with refuses("skin: joints and weights are required without a Geometry"):
        skin(np.tile(np.eye(4), (3, 1, 1)), positions=np.zeros((2, 3)))
    with refuses(r"skin: joints and weights expected \(V, K\) for 2 vertices"):
        skin(np.tile(np.eye(4), (3, 1, 1)), positions=np.zeros((2, 3)), joints=np.zeros((3, 4), dtype=int),
             weights=np.ones((3, 4)))


def test_to_root_with_the_wrong_bone_count():
    with refuses(r"to_root: expected \(\.\.\., 3, 4, 4\), got \(2, 4, 4\)"):
        to_root(np.tile(np.eye(4), (2, 1, 1)), skeleton())
    with refuses(r"to_root: expected a pose of \(\.\.\., 3, 3\) translations, got \(2, 3\)"):
        to_root(LocalPose(np.zeros((2, 3)), np.zeros((2, 4)), np.ones((2, 3))), skeleton())


def test_blend_refusals():
    sk = skeleton()
    rest = LocalPose.rest(sk)
    with refuses("blend: no poses given"):
        blend(sk, [], [])
    with refuses(r"blend: expected 2 weights, got shape \(3,\)"):
        blend(sk, [rest, rest], [1.0, 0.0, 0.0])
    with refuses("blend: weights must be finite"):
        blend(sk, [rest], [np.nan])
    with refuses(r"blend: negative weight in \[1.0, -0.5\]"):
        blend(sk, [rest, rest], [1.0, -0.5])
    with refuses(r"blend: masks expected \(2, 3\), got \(2, 2\)"):
        blend(sk, [rest, rest], [1.0, 1.0], masks=np.ones((2, 2)))
    with refuses(r"blend: override bone index 9 out of range \[0, 3\)"):
        blend(sk, [rest], [1.0], overrides=[BoneOverride(9, translation=[0, 0, 0])])
    with refuses("unknown bone 'tail'"):
        blend(sk, [rest], [1.0], overrides=[BoneOverride("tail", translation=[0, 0, 0])])


def test_shape_helpers_name_what_was_expected():
    with refuses(r"rotations: expected \(\.\.\., 4\), got \(3, 5\)"):
        check_shape("rotations", np.zeros((3, 5)), (4,))
    with refuses("Euler order must be a permutation of XYZ, got 'XXY'"):
        euler_to_quat(np.zeros(3), "XXY")
    with refuses(r"bounding_sphere: expected \(\.\.\., N, 3\), got \(4,\)"):
        bounding_sphere(np.zeros(4))
    with refuses("bounding_sphere: no points"):
        bounding_sphere(np.zeros((0, 3)))


def test_blend_additive_mask_of_the_wrong_length():
    from dragonfly_addon.core import AdditiveLayer

    sk = skeleton()
    rest = LocalPose.rest(sk)
    with refuses(r"blend: additive mask expected \(3,\), got \(2,\)"):
        blend(sk, [rest], [1.0], additive=[AdditiveLayer(rest, rest, mask=np.ones(2))])
