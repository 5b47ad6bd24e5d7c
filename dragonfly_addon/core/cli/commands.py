"""The ``dragonfly`` command line (also ``python -m dragonfly_addon.core``): inspect, skin, reduce, compress and
validate models.

No Blender needed. Every subcommand has ``--help``, prints plain text (or JSON with ``--json``) on stdout, and
reports a failure as one line on stderr (``dragonfly: error: ...``) with a non-zero exit status; ``--debug`` adds
the traceback. Exit status: 0 success, 1 bad input (an invalid model, a missing file, an unknown take),
2 bad command line, 3 an internal error (a bug: please report it with the ``--debug`` output).

Models are read through the format registry of :mod:`dragonfly_addon.core.formats`, keyed by file extension.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import traceback
from pathlib import Path

import numpy as np

from .. import kernels
from ..errors import DragonflyError
from ..formats import FORMATS, read_model
from ..model import AnimatedModel

EXIT_OK, EXIT_INVALID, EXIT_USAGE, EXIT_INTERNAL = 0, 1, 2, 3


class CommandError(DragonflyError):
    """A command that cannot run as asked (no geometry to skin, a reader that is not installed, ...)."""


# ----------------------------------------------------------------------------------------------------- loading


def load_model(path: str | Path) -> AnimatedModel:
    """Read any model the format registry knows (:mod:`..formats`), by extension; raises :class:`CommandError`
    for unknown extensions and missing files."""
    path = Path(path)
    if path.suffix.lower() not in FORMATS or FORMATS[path.suffix.lower()].read is None:
        known = ", ".join(sorted(e for e, f in FORMATS.items() if f.read is not None))
        raise CommandError(f"{path}: unknown model format {path.suffix or '(no extension)'!r}; known: {known}")
    if not path.is_file():
        raise CommandError(f"{path}: no such file" if not path.exists() else f"{path}: not a file")
    model = read_model(path)
    if not isinstance(model, AnimatedModel):
        raise CommandError(f"{path}: the {path.suffix} reader returned {type(model).__name__}, not an AnimatedModel")
    return model


# ----------------------------------------------------------------------------------------------------- helpers


def _finite(value):
    """JSON-safe numbers: infinities and NaN become None (strict JSON has no Infinity)."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, np.generic):
        return _finite(value.item())
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    return value


def _print_json(data) -> None:
    print(json.dumps(_finite(data), indent=2, ensure_ascii=False))


def _sphere(center, radius, of: str) -> dict:
    return {"center": [float(c) for c in center], "radius": float(radius), "of": of}


def _rest_sphere(model: AnimatedModel) -> dict | None:
    from ..bounds import bounding_sphere
    from ..pose import rest_to_root
    if model.geometry is not None and model.geometry.vertex_count:
        return _sphere(*bounding_sphere(model.geometry.positions), "rest mesh")
    if model.skeleton.bone_count:
        return _sphere(*bounding_sphere(rest_to_root(model.skeleton)[:, :3, 3]), "rest skeleton joints")
    return None


def _sphere_text(sphere: dict | None) -> str:
    if sphere is None:
        return "none (no vertices, no bones)"
    center = ", ".join(f"{c:.6g}" for c in sphere["center"])
    return f"center ({center}), radius {sphere['radius']:.6g} (of the {sphere['of']})"


def _pick_take(model: AnimatedModel, name: str | None):
    if name is not None:
        return model.take(name)  # raises naming the known takes
    if len(model.takes) == 1:
        return model.takes[0]
    known = ", ".join(repr(t.name) for t in model.takes) or "none"
    raise CommandError(f"choose a take with --take (the model has {len(model.takes)} takes: {known})")


def _check_tolerance(args) -> None:
    """Refuse a bad --tolerance or --distance before any file is read (the library would say the same, later)."""
    if not (math.isfinite(args.tolerance) and args.tolerance >= 0):
        raise CommandError(f"--tolerance must be a finite number >= 0, got {args.tolerance}")
    if args.distance is not None and not (math.isfinite(args.distance) and args.distance > 0):
        raise CommandError(f"--distance must be a finite number > 0, got {args.distance}")


def _check_output(output: Path, command: str) -> None:
    if output.suffix.lower() != ".dfly":
        raise CommandError(f"{output}: {command} writes .dfly files; give the output a .dfly name")
    folder = output.parent if str(output.parent) else Path(".")
    if not folder.is_dir():
        raise CommandError(f"{output}: the output folder {folder} does not exist")
    if output.is_dir():
        raise CommandError(f"{output}: is a folder, not a file")


def _selected(model: AnimatedModel, names: list[str] | None, command: str | None = None) -> list[str]:
    """The take names a command works on: ``names`` (each must exist) or every take of the model (with a
    ``command`` named, a model without takes is refused)."""
    if command is not None and not model.takes:
        raise CommandError(f"the model has no takes to {command}")
    for name in names or ():
        model.take(name)  # an unknown name fails before any work, naming the known takes
    return list(names) if names else [t.name for t in model.takes]


# ----------------------------------------------------------------------------------------------------- commands


def _info(args, model: AnimatedModel) -> dict:
    """What ``info`` reports, as the JSON it prints."""
    from ..formats.dfly import take_record_size
    from ..offline.compression import encoding

    skeleton = model.skeleton
    g = model.geometry
    return {
        "file": str(args.model), "format": Path(args.model).suffix.lower().lstrip("."), "name": model.name,
        "bones": skeleton.bone_count, "roots": [skeleton.names[i] for i in np.flatnonzero(skeleton.parents < 0)],
        "depth": int(skeleton.depth.max(initial=-1)) + 1,
        "bone_names": list(skeleton.names),
        "vertices": None if g is None else g.vertex_count,
        "triangles": None if g is None else g.triangle_count,
        "influences_per_vertex": None if g is None else g.all_influences()[0].shape[1],
        "uv_sets": None if g is None else sum(uv is not None for uv in (g.uv0, g.uv1)),
        "normals": None if g is None else g.normals is not None,
        "materials": [{"name": m.name, "texture": m.texture or None,
                       "embedded_image_bytes": None if m.image is None else len(m.image)} for m in model.materials],
        "takes": [{"name": t.name, "start": t.start, "duration": t.duration, "keys": t.key_count,
                   "tracks": len(t.tracks), "loop": t.loop.name.lower(), "compressed": encoding(t) is not None,
                   "stored_bytes": take_record_size(t, model.skeleton)} for t in model.takes],
        "bounding_sphere": _rest_sphere(model),
    }


def _info_text(info: dict, model: AnimatedModel) -> list[str]:
    g = model.geometry
    lines = [f"{info['file']}: {model.name!r} ({info['format']})",
             f"bones: {info['bones']} (depth {info['depth']}; roots: {', '.join(info['roots']) or 'none'})"]
    if g is None:
        lines.append("geometry: none (skeleton and takes only)")
    else:
        lines.append(f"vertices: {g.vertex_count}, triangles: {g.triangle_count}, influences per vertex: "
                     f"{info['influences_per_vertex']}, UV sets: {info['uv_sets']}, "
                     f"normals: {'yes' if info['normals'] else 'no'}")
    lines.append(f"materials: {len(model.materials)}")
    for m in info["materials"]:
        image = "" if m["embedded_image_bytes"] is None else f", {m['embedded_image_bytes']} bytes embedded"
        lines.append(f"  {m['name']}" + (f" (texture {m['texture']}{image})" if m["texture"] or image else ""))
    lines.append(f"bounding sphere: {_sphere_text(info['bounding_sphere'])}")
    lines.append(f"takes: {len(model.takes)}")
    width = max((len(t["name"]) for t in info["takes"]), default=0)
    for t in info["takes"]:
        lines.append(f"  {t['name']:{width}s}  duration {t['duration']:.6g} s  keys {t['keys']}  "
                     f"tracks {t['tracks']}  loop {t['loop']}  {'compressed' if t['compressed'] else 'raw'} "
                     f"{t['stored_bytes']} bytes" + (f"  start {t['start']:.6g} s" if t["start"] else ""))
    return lines


def cmd_info(args) -> int:
    model = load_model(args.model)
    info = _info(args, model)
    if args.json:
        _print_json(info)
    else:
        print("\n".join(_info_text(info, model)))
    return EXIT_OK


def _skin_palette(args, model: AnimatedModel):
    """The take ``skin`` poses (None for --rest) and its palette."""
    from ..pose import bind_pose, final_poses, pose_palette
    from ..sampling import sample

    if args.rest:
        if args.take is not None:
            raise CommandError("--rest skins the bind pose; it takes no --take")
        return None, final_poses(bind_pose(model.skeleton), model.skeleton)
    take = _pick_take(model, args.take)
    return take, pose_palette(sample(take, model.skeleton, args.time), model.skeleton)


def _skin_outputs(args) -> tuple[Path, Path | None]:
    out = Path(args.out)
    if out.suffix.lower() != ".npy":
        out = out.with_name(out.name + ".npy")  # what numpy.save would do anyway; said so in the output
    return out, out.with_name(out.stem + "_normals.npy") if args.normals else None


def cmd_skin(args) -> int:
    from ..bounds import bounding_sphere
    from ..skinning import skin

    if not math.isfinite(args.time):
        raise CommandError(f"--time must be a finite number of seconds, got {args.time}")
    model = load_model(args.model)
    g = model.geometry
    if g is None:
        raise CommandError(f"{args.model}: the model has no geometry to skin (it holds a skeleton and takes only)")
    take, palette = _skin_palette(args, model)
    if args.normals and g.normals is None:
        raise CommandError(f"{args.model}: --normals asked for, but the model has no normals")
    positions, normals = skin(palette, g, method=args.method)
    out, normals_out = _skin_outputs(args)
    np.save(out, np.ascontiguousarray(positions, dtype=np.float64))
    if normals_out is not None:
        np.save(normals_out, np.ascontiguousarray(normals, dtype=np.float64))
    sphere = _sphere(*bounding_sphere(positions), "skinned mesh") if g.vertex_count else None
    result = {"positions": str(out), "normals": None if normals_out is None else str(normals_out),
              "vertices": g.vertex_count, "take": None if take is None else take.name,
              "time": None if take is None else args.time, "rest": bool(args.rest), "method": args.method,
              "bounding_sphere": sphere}
    if args.json:
        _print_json(result)
        return EXIT_OK
    pose = "the bind pose" if take is None else f"take {take.name!r} at t={args.time:.6g} s"
    print(f"wrote {out}: {g.vertex_count} positions (V, 3) float64, model space, {pose}")
    if normals_out is not None:
        print(f"wrote {normals_out}: {g.vertex_count} unit normals (V, 3) float64")
    print(f"bounding sphere: {_sphere_text(sphere)}")
    return EXIT_OK


def _measured_job(args, command: str, model_job) -> tuple[AnimatedModel, float, list[dict]]:
    """What reduce and compress share: check the arguments, read the input, run ``model_job`` (``reduce_model`` or
    ``compress_model`` of :mod:`..offline.models`) on the chosen takes, write the .dfly. Returns the input model,
    the tolerance in model units and one report dict per take worked on."""
    from ..formats.dfly import save

    _check_tolerance(args)
    _check_output(Path(args.output), command)
    model = load_model(args.input)
    tolerance = args.tolerance * (model.skeleton.height() if args.relative else 1.0)
    # compress refuses a model without takes; either refuses an unknown --take with model.take's own message
    names = _selected(model, args.take, "compress" if command == "compress" else None)
    result, reports = model_job(model, tolerance, names)
    save(result, args.output)
    return model, tolerance, [r.as_dict() for r in reports]


def _totals(reports: list[dict], keys: tuple[str, ...]) -> dict:
    totals = {key: sum(r[key] for r in reports) for key in keys}
    totals["max_error"] = max((r["max_error"] for r in reports), default=0.0)
    totals["p99_error"] = max((r["p99_error"] for r in reports), default=0.0)
    totals["ratio"] = totals["bytes_before"] / totals["bytes_after"] if totals["bytes_after"] else math.inf
    return totals


def _measured_header(args, verb: str, count: int, tolerance: float) -> str:
    return (f"{verb} {count} take(s) of {args.input} with tolerance {tolerance:.6g}"
            + (f" ({args.tolerance:g} of the skeleton's height)" if args.relative else ""))


def cmd_reduce(args) -> int:
    try:
        from ..offline.models import reduce_model
    except ImportError as error:
        raise CommandError(f"key-frame reduction (dragonfly_addon.core.offline.reduction) is not available: "
                           f"{error}") from None

    def job(model, tolerance, names):
        return reduce_model(model, tolerance, distance=args.distance, takes=names)

    _, tolerance, reports = _measured_job(args, "reduce", job)
    totals = _totals(reports, ("keys_before", "keys_after", "bytes_before", "bytes_after"))
    if args.json:
        _print_json({"input": str(args.input), "output": str(args.output), "tolerance": tolerance,
                     "distance": args.distance, "takes": reports, "total": totals})
        return EXIT_OK
    print(_measured_header(args, "reduced", len(reports), tolerance)
          + (f", virtual vertices at {args.distance:g}" if args.distance is not None else "") + f" -> {args.output}")
    width = max([len(r["take"]) for r in reports] + [5])
    print(f"  {'take':{width}s}  {'keys before':>11s}  {'after':>9s}  {'bytes before':>12s}  {'after':>10s}  "
          f"{'ratio':>7s}  {'max error':>10s}  {'p99 error':>10s}")
    for r in reports + ([totals | {"take": "total"}] if len(reports) > 1 else []):
        ratio = r["bytes_before"] / r["bytes_after"] if r["bytes_after"] else math.inf
        print(f"  {r['take']:{width}s}  {r['keys_before']:11d}  {r['keys_after']:9d}  {r['bytes_before']:12d}  "
              f"{r['bytes_after']:10d}  {ratio:6.1f}:1  {r['max_error']:10.4g}  {r['p99_error']:10.4g}")
    return EXIT_OK


def _resample_rate(text: str):
    """``--resample``: "auto", "none" or a rate in Hz."""
    if text in ("auto", "none"):
        return None if text == "none" else "auto"
    try:
        rate = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected auto, none or a rate in Hz, got {text!r}") from None
    if not (math.isfinite(rate) and rate > 0):
        raise argparse.ArgumentTypeError(f"a resampling rate must be a positive number of Hz, got {text!r}")
    return rate


def _print_compress_table(reports: list[dict], totals: dict) -> None:
    width = max([len(r["take"]) for r in reports] + [5])
    print(f"  {'take':{width}s}  {'keys before':>11s}  {'after':>9s}  {'bytes before':>12s}  {'after':>10s}  "
          f"{'ratio':>7s}  {'max error':>10s}  {'p99 error':>10s}  {'q/v/f/d':>11s}  {'bits/value':>10s}  "
          f"{'seconds':>7s}")
    for r in reports + ([totals | {"take": "total", "bits_per_value": None}] if len(reports) > 1 else []):
        channels = f"{r['quantized']}/{r['verbatim']}/{r['folded']}/{r['dropped']}"
        bits = "-" if r["bits_per_value"] is None else f"{r['bits_per_value']:.2f}"
        print(f"  {r['take']:{width}s}  {r['keys_before']:11d}  {r['keys_after']:9d}  {r['bytes_before']:12d}  "
              f"{r['bytes_after']:10d}  {r['ratio']:6.1f}:1  {r['max_error']:10.4g}  {r['p99_error']:10.4g}  "
              f"{channels:>11s}  {bits:>10s}  {r['seconds']:7.2f}")
    for r in reports:
        if r["resampled"]:
            print(f"  {r['take']}: {len(r['resampled'])} channel(s) resampled at {r['sample_rate']:g} Hz")
        if not r["encoded"]:
            print(f"  {r['take']}: {r['note']}")
    print("  q/v/f/d: channels quantised / stored verbatim as float64 (the folded ones among them) / folded to one "
          "key / dropped (equal to the rest pose)\n"
          "  bytes before: raw float32 keys; after: the take's record in the .dfly file")


def cmd_compress(args) -> int:
    from ..offline.models import compress_model

    def job(model, tolerance, names):
        return compress_model(model, tolerance, distance=args.distance, effort=args.effort, resample=args.resample,
                              takes=names)

    _, tolerance, reports = _measured_job(args, "compress", job)
    totals = _totals(reports, ("keys_before", "keys_after", "bytes_before", "bytes_after", "quantized", "verbatim",
                               "folded", "dropped", "stream_bytes", "evaluations", "seconds"))
    distance = reports[0]["distance"]  # the same for every take: given, or the skeleton's default
    if args.json:
        _print_json({"input": str(args.input), "output": str(args.output), "tolerance": tolerance,
                     "distance": distance, "effort": args.effort, "takes": reports, "total": totals})
        return EXIT_OK
    print(_measured_header(args, "compressed", len(reports), tolerance)
          + f", virtual vertices at {distance:.6g}, effort {args.effort} -> {args.output}")
    _print_compress_table(reports, totals)
    return EXIT_OK


def cmd_validate(args) -> int:
    from ..sampling import compile_take
    try:
        model = load_model(args.model)
        for take in model.takes:  # every track resolves to a bone and packs for sampling
            if hasattr(take, "check"):  # a compressed take: every stream now (loading checks the structure only)
                take.check()
            compile_take(take, model.skeleton).sample(np.array([take.start, take.end]))
    except DragonflyError as error:
        message = _one_line(error)
        if args.json:
            _print_json({"file": str(args.model), "valid": False, "error": message})
        print(f"dragonfly: error: {message}", file=sys.stderr)
        if args.debug:
            traceback.print_exception(error)
        return EXIT_INVALID
    g = model.geometry
    summary = (f"{model.skeleton.bone_count} bones, {'no geometry' if g is None else f'{g.vertex_count} vertices'}, "
               f"{len(model.materials)} materials, {len(model.takes)} takes")
    if args.json:
        _print_json({"file": str(args.model), "valid": True, "error": None, "bones": model.skeleton.bone_count,
                     "vertices": None if g is None else g.vertex_count, "materials": len(model.materials),
                     "takes": len(model.takes)})
    else:
        print(f"{args.model}: valid ({summary})")
    return EXIT_OK


def cmd_convert(args) -> int:
    """Read IN, optionally reduce or compress its takes, write OUT; formats by extension (the registry)."""
    from ..formats import Y_UP_TO_Z_UP, format_of, write_model
    from ..formats.directx_x import rotate_model
    from ..offline.models import compress_model, reduce_model

    for label, value in (("--reduce", args.reduce), ("--compress", args.compress)):
        if value is not None and not (math.isfinite(value) and value >= 0):
            raise CommandError(f"{label} must be a finite number >= 0, got {value}")
    if args.reduce is not None and args.compress is not None:
        raise CommandError("give --reduce or --compress, not both")
    source, target = Path(args.input), Path(args.output)
    writer = format_of(target, "write")  # refuses an unknown or read-only output extension, naming the writable
    options = {}
    if args.cubic_as_linear is not None:
        if not (math.isfinite(args.cubic_as_linear) and args.cubic_as_linear > 0):
            raise CommandError(f"--cubic-as-linear must be a finite number > 0, got {args.cubic_as_linear}")
        if "cubic_tolerance" not in writer.write_options:
            raise CommandError(f"--cubic-as-linear is for glTF outputs; {target} is {writer.label}")
        options["cubic_tolerance"] = args.cubic_as_linear
    folder = target.parent if str(target.parent) else Path(".")
    if not folder.is_dir():
        raise CommandError(f"{target}: the output folder {folder} does not exist")
    model = load_model(source)
    reader = format_of(source, "read")
    if reader.up_axis != writer.up_axis:  # as Blender's importers and exporters turn Y-up and Z-up
        rotation = np.array(Y_UP_TO_Z_UP)
        model = rotate_model(model, rotation if reader.up_axis == "Y" else rotation.T)
    reports, job = [], None
    if args.reduce is not None or args.compress is not None:
        names = _selected(model, args.take, "compress" if args.compress is not None else None)
        if args.reduce is not None:
            job = "reduced"
            model, reports = reduce_model(model, args.reduce, relative=args.relative, distance=args.distance,
                                          takes=names)
        else:
            job = "compressed"
            model, reports = compress_model(model, args.compress, relative=args.relative, distance=args.distance,
                                            effort=args.effort, takes=names)
    write_model(model, target, **options)
    g = model.geometry
    reports = [r.as_dict() for r in reports]
    if args.json:
        _print_json({"input": str(source), "output": str(target), "input_format": reader.label,
                     "output_format": writer.label, "rotated": reader.up_axis != writer.up_axis,
                     "bones": model.skeleton.bone_count, "vertices": None if g is None else g.vertex_count,
                     "materials": len(model.materials), "takes": len(model.takes), "job": job, "reports": reports})
        return EXIT_OK
    turn = f" (turned {reader.up_axis}-up to {writer.up_axis}-up)" if reader.up_axis != writer.up_axis else ""
    print(f"converted {source} ({reader.label}) -> {target} ({writer.label}){turn}: {model.skeleton.bone_count} "
          f"bones, {'no geometry' if g is None else f'{g.vertex_count} vertices'}, {len(model.materials)} "
          f"materials, {len(model.takes)} takes")
    for r in reports:
        print(f"  {job} {r['take']}: keys {r['keys_before']} -> {r['keys_after']}, bytes {r['bytes_before']} -> "
              f"{r['bytes_after']}, max error {r['max_error']:.4g}")
    return EXIT_OK


# ----------------------------------------------------------------------------------------------------- parser


def _version() -> str:
    try:
        from importlib.metadata import version
        return version("dragonfly-animation")
    except Exception:  # noqa: BLE001 - not installed (a source checkout), or broken metadata
        return "unknown (not installed)"


def _add_info(commands, common) -> None:
    info = commands.add_parser("info", parents=[common], help="bones, takes, vertices, materials, bounding sphere",
                               description="Summarise a model: bones, takes (name, duration, keys), vertices, "
                                           "materials and the bounding sphere of the rest mesh (of the rest "
                                           "skeleton's joints when there is no mesh).")
    info.add_argument("model", type=Path, help="model file (.dfly, .bvh, .x)")
    info.set_defaults(run=cmd_info)


def _add_skin(commands, common) -> None:
    skin = commands.add_parser("skin", parents=[common], help="skinned vertex positions at a time of a take",
                               description="Skin the mesh at TIME seconds of a take (or in the bind pose with "
                                           "--rest) and save the positions, (V, 3) float64 in model space, as a "
                                           ".npy file. With --normals the unit normals go to OUT_normals.npy "
                                           "next to it (out.npy -> out_normals.npy).")
    skin.add_argument("model", type=Path, help="model file (.dfly, .bvh, .x)")
    skin.add_argument("--take", help="take name (may be left out when the model has exactly one take)")
    skin.add_argument("--time", type=float, default=0.0, metavar="SECONDS",
                      help="time on the take's clock, in seconds (default 0); the take's loop mode applies outside "
                           "it")
    skin.add_argument("--rest", action="store_true", help="skin the bind pose instead of a take")
    skin.add_argument("--out", required=True, type=Path, help="output .npy file for the positions")
    skin.add_argument("--normals", action="store_true", help="also save the skinned normals (OUT_normals.npy)")
    skin.add_argument("--method", choices=("linear", "dual_quaternion"), default="linear",
                      help="skinning method (default linear blend)")
    skin.set_defaults(run=cmd_skin)


def _measured_parent() -> argparse.ArgumentParser:
    """reduce and compress: a model in, a .dfly out, a model-space tolerance at virtual vertices."""
    measured = argparse.ArgumentParser(add_help=False)
    measured.add_argument("input", type=Path, help="model file (.dfly, .bvh, .x)")
    measured.add_argument("output", type=Path, help="output .dfly file")
    measured.add_argument("--tolerance", type=float, required=True, metavar="T",
                          help="largest allowed virtual-vertex error, in model units (see --relative); 0 is exact")
    measured.add_argument("--distance", type=float, default=None, metavar="D",
                          help="virtual vertex distance from each bone (default: 2%% of the skeleton's height)")
    measured.add_argument("--relative", action="store_true",
                          help="T is a fraction of the skeleton's height (e.g. 0.0003) rather than model units")
    return measured


def _add_reduce(commands, common, measured) -> None:
    reduce = commands.add_parser("reduce", parents=[common, measured], help="key-frame reduction with its report",
                                 description="Drop the keys that interpolation reproduces within TOLERANCE, "
                                             "measured at virtual vertices DISTANCE from each bone in model space, "
                                             "and write the result as .dfly. Prints keys and bytes before and after "
                                             "and the max and 99th percentile error per take.")
    reduce.add_argument("--take", action="append", metavar="NAME", help="reduce only this take (repeatable)")
    reduce.set_defaults(run=cmd_reduce)


def _add_compress(commands, common, measured) -> None:
    compress = commands.add_parser("compress", parents=[common, measured],
                                   help="lossy take compression with its report",
                                   description="Keep every key but store each channel on an integer lattice as "
                                               "Rice-coded residuals, with steps chosen so that no virtual vertex "
                                               "(DISTANCE from each bone, model space) moves more than TOLERANCE "
                                               "at any key time, and write the result as .dfly (format version 2). "
                                               "Prints keys and bytes before (raw float32 keys) and after (the "
                                               "take's record in the file), the max and 99th percentile error, the "
                                               "channels quantised / verbatim / folded / dropped, bits per value "
                                               "and seconds per take.")
    compress.add_argument("--effort", choices=("best", "fast"), default="best",
                          help="best (default): per-channel steps, smaller files; fast: one step factor for all "
                               "channels, several times quicker")
    compress.add_argument("--resample", type=_resample_rate, default="auto", metavar="auto|none|HZ",
                          help="auto (default): also try CUBICSPLINE channels and LINEAR ones on irregular key times "
                               "resampled on a uniform grid, keep the smaller; none: never; HZ: try that rate")
    compress.add_argument("--take", action="append", metavar="NAME", help="compress only this take (repeatable)")
    compress.set_defaults(run=cmd_compress)


def _add_validate(commands, common) -> None:
    validate = commands.add_parser("validate", parents=[common], help="exit 0 for a valid model, 1 with the error",
                                   description="Read the model with every check (checksums, counts, indices, "
                                               "finite values, core rules) and compile its takes; print 'valid' "
                                               "and exit 0, or one error line on stderr and exit 1.")
    validate.add_argument("model", type=Path, help="model file (.dfly, .bvh, .x)")
    validate.set_defaults(run=cmd_validate)


def _add_convert(commands, common) -> None:
    convert = commands.add_parser(
        "convert", parents=[common], help="convert between model formats, optionally reducing or compressing",
        description="Read IN and write OUT, each in the format its extension names (.dfly, .bvh (read only), .x, "
                    ".glb, .gltf). A Y-up file (.x, .bvh, glTF) written as Z-up .dfly is turned as Blender's "
                    "importers turn it, and back. --reduce or --compress first runs key-frame reduction or "
                    "compression on the takes, with TOL in model units (or a fraction of the skeleton's height "
                    "with --relative); only .dfly keeps compressed takes compressed, other formats get their keys.")
    convert.add_argument("input", type=Path, help="model file to read")
    convert.add_argument("output", type=Path, help="model file to write (atomically)")
    convert.add_argument("--reduce", type=float, metavar="TOL", help="reduce the takes to tolerance TOL first")
    convert.add_argument("--compress", type=float, metavar="TOL", help="compress the takes to tolerance TOL first")
    convert.add_argument("--relative", action="store_true", help="TOL is a fraction of the skeleton's height")
    convert.add_argument("--distance", type=float, default=None, metavar="D",
                         help="virtual vertex distance from each bone (default: 2%% of the skeleton's height)")
    convert.add_argument("--effort", choices=("best", "fast"), default="best", help="compression effort")
    convert.add_argument("--take", action="append", metavar="NAME", help="reduce/compress only this take")
    convert.add_argument("--cubic-as-linear", type=float, metavar="TOL", default=None,
                         help="glTF output: write CUBICSPLINE channels as LINEAR keys within TOL (radians for "
                              "rotations, fraction of the skeleton height for translations), for importers that "
                              "drop CUBICSPLINE tangents (Blender's)")
    convert.set_defaults(run=cmd_convert)


def build_parser() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--json", action="store_true", default=argparse.SUPPRESS, help="print JSON instead of text")
    common.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                        help="show the traceback of an error")
    readable = ", ".join(sorted(e for e, f in FORMATS.items() if f.read))
    parser = argparse.ArgumentParser(
        prog="dragonfly", parents=[common],
        description="Inspect, skin, reduce, compress and validate Dragonfly animated models (no Blender needed).",
        epilog=f"Model formats read (by extension): {readable}. Exit status: 0 success, "
               "1 bad input, 2 bad command line, 3 internal error.")
    parser.add_argument("--version", action="version", version=f"%(prog)s {_version()}; kernels: {kernels.active()}")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    _add_info(commands, common)
    _add_skin(commands, common)
    measured = _measured_parent()
    _add_reduce(commands, common, measured)
    _add_compress(commands, common, measured)
    _add_validate(commands, common)
    _add_convert(commands, common)
    return parser


def _one_line(error: BaseException) -> str:
    if isinstance(error, OSError) and error.strerror:
        text = f"{error.filename}: {error.strerror}" if error.filename else error.strerror
    else:
        text = str(error) or type(error).__name__
    return " ".join(part.strip() for part in text.splitlines() if part.strip())


def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the exit status (the console script passes it to ``sys.exit``)."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as stop:  # --help, --version and usage errors (argparse has printed them)
        return stop.code if isinstance(stop.code, int) else EXIT_USAGE
    args.json = getattr(args, "json", False)
    args.debug = getattr(args, "debug", False)
    try:
        return args.run(args)
    except KeyboardInterrupt:
        print("dragonfly: interrupted", file=sys.stderr)
        return 130
    except (DragonflyError, OSError) as error:
        print(f"dragonfly: error: {_one_line(error)}", file=sys.stderr)
        if args.debug:
            traceback.print_exception(error)
        return EXIT_INVALID
    except Exception as error:  # noqa: BLE001 - the promise: one line, never a traceback without --debug
        print(f"dragonfly: internal error: {type(error).__name__}: {_one_line(error)} "
              "(run again with --debug for the traceback, and please report it)", file=sys.stderr)
        if args.debug:
            traceback.print_exception(error)
        return EXIT_INTERNAL


if __name__ == "__main__":
    sys.exit(main())
