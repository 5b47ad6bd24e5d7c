"""Compressed takes in Blender: File > Export Dragonfly with "Compress Takes", importing a compressed .dfly (the
action plays the decoded keys), and ``scripts/convert.py --compress``."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from blender_fixtures import ASSETS, clean_blender

from dragonfly_addon.core import AnimatedModel, compress, dfly, encoding
from dragonfly_addon.core.errors import DragonflyError
from dragonfly_addon.core.offline.reduction import key_times, virtual_vertex_error
from dragonfly_addon.io import export_file, import_file
from dragonfly_addon.io.model import armature_to_model

__all__ = ["clean_blender"]
ROOT = Path(__file__).resolve().parents[2]
FIGURE = ASSETS / "gltf" / "RiggedFigure" / "RiggedFigure.glb"
CLIP = ASSETS / "bvh" / "131_01.bvh"


def _need(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"shared asset {path} is absent")
    return path


def _max_error(reference, candidate, skeleton) -> float:
    distance = 0.02 * skeleton.height()
    errors = virtual_vertex_error(reference, candidate, skeleton, key_times(reference), distance)
    return float(errors.max(initial=0.0))


def test_export_operator_compresses_every_take_within_the_tolerance(clean_blender, tmp_path):
    from dragonfly_addon.operators import files as operators

    armature = import_file(clean_blender, str(_need(FIGURE)))
    plain, _ = armature_to_model(armature, context=clean_blender)
    operators.register()
    try:
        clean_blender.view_layer.objects.active = armature
        path = tmp_path / "figure.dfly"
        assert bpy.ops.dragonfly.export_dfly(filepath=str(path), compress=True, tolerance=0.001) == {"FINISHED"}
        uncompressed = tmp_path / "plain.dfly"
        assert bpy.ops.dragonfly.export_dfly(filepath=str(uncompressed)) == {"FINISHED"}
    finally:
        operators.unregister()
    data = path.read_bytes()
    assert int.from_bytes(data[8:12], "little") == dfly.PACKED_CODEC_VERSION  # compressed takes inside
    assert int.from_bytes(uncompressed.read_bytes()[8:12], "little") == 1
    saved = dfly.load(path)
    assert [t.name for t in saved.takes] == [t.name for t in plain.takes]
    tolerance = 0.001 * plain.skeleton.height()
    for take, original in zip(saved.takes, plain.takes):
        assert encoding(take) is not None
        assert _max_error(original, take, plain.skeleton) <= tolerance


def test_a_compressed_dfly_imports_and_plays_its_decoded_keys(clean_blender, tmp_path):
    from dragonfly_addon.core.formats.bvh import read_bvh

    model = read_bvh(_need(CLIP))
    height = model.skeleton.height()
    compressed, report = compress(model.takes[0], model.skeleton, 3e-4 * height, effort="fast")
    assert report.ratio >= 10
    path = tmp_path / "clip.dfly"
    dfly.save(AnimatedModel(model.skeleton, takes=[compressed], name="clip"), path)
    armature = import_file(clean_blender, str(path))
    back, _ = armature_to_model(armature, context=clean_blender)
    (take,) = back.takes
    assert encoding(take) is None  # read back from the action: ordinary keys again
    # the action holds the decoded keys: it plays the compressed take to the bridge's float32 precision (an
    # uncompressed .dfly of this clip reads back 1.7e-6 x height off too), far closer than the original
    to_compressed = _max_error(compressed, take, model.skeleton)
    assert to_compressed <= 1e-5 * height
    assert to_compressed < _max_error(model.takes[0], take, model.skeleton) / 10


def test_export_options_are_refused_for_other_formats(clean_blender, tmp_path):
    armature = import_file(clean_blender, str(_need(FIGURE)))
    with pytest.raises(DragonflyError, match="only for .dfly"):
        export_file(clean_blender, armature, str(tmp_path / "figure.glb"), compress=0.001)
    assert not (tmp_path / "figure.glb").exists()
    reports = export_file(clean_blender, armature, str(tmp_path / "figure.dfly"), compress=0.001, effort="fast")
    assert reports and all(r.effort == "fast" and r.max_error <= r.tolerance for r in reports)


def test_convert_script_compresses_dfly_outputs(tmp_path):
    source = _need(FIGURE)
    script = ROOT / "scripts" / "convert.py"
    run = subprocess.run([sys.executable, str(script), str(source), "--to", "dfly", "--out", str(tmp_path / "out"),
                          "--compress", "0.01", "--jobs", "1", "--quiet"], capture_output=True, text=True,
                         timeout=900, check=False)
    assert run.returncode == 0, run.stdout + run.stderr
    model = dfly.load(tmp_path / "out" / "RiggedFigure.dfly")
    assert all(encoding(take) is not None for take in model.takes)
    refused = subprocess.run([sys.executable, str(script), str(source), "--to", "glb", "--out", str(tmp_path / "g"),
                              "--compress", "0.01"], capture_output=True, text=True, timeout=300, check=False)
    assert refused.returncode == 2 and "only .dfly" in refused.stderr
    assert not np.any([p.suffix == ".glb" for p in (tmp_path / "g").glob("*")] if (tmp_path / "g").exists() else [])
