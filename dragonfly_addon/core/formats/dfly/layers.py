"""Reading ``.dfly``: the LAYR section (format version 4), the editor layers of some takes.

Per layered take: its name (a take of the TAKE section, once), the active layer and layer count, the base tracks
(stored like a take's keyed tracks) and each layer: name, weight, range start / end, falloff, mute, solo, key times,
and per bone it drives a channel mask and that many key arrays (one row per key time). Every field is checked where
it is read; an error names the take, layer, bone or field and its byte offset.
"""

from __future__ import annotations

import numpy as np

from ...animation import CHANNEL_WIDTH, CHANNELS, Take
from ...layers import LayerData, TakeLayers
from .layout import _CHANNEL_BITS, _FLOAT_CODES
from .sections import _Converting, _min_size, _SectionReader
from .takes import _increasing, _read_keyed_tracks, _track_header


def _read_layers(r: _SectionReader, count: int, takes: list[Take], bones: set) -> None:
    """Attach the section's layers to ``takes`` (``Take.layers``)."""
    _min_size(r, count, 4 + 8 + 4, "layered takes")
    by_name = {take.name: take for take in takes}
    seen: set = set()
    for i in range(count):
        at = r.pos
        name = r.string(f"layered take #{i} name")
        take = by_name.get(name)
        if take is None:
            raise r.fail(f"layers for take {name!r}, which the TAKE section does not have", at)
        if name in seen:
            raise r.fail(f"take {name!r} has layers twice", at)
        seen.add(name)
        where = f"take {name!r} layers"
        counts_at = r.pos
        active, layer_count = r.unpack("II", f"{where} active layer and layer count")
        _min_size(r, layer_count, 4 + 34 + 4 + 4, f"layers of take {name!r}")
        if layer_count and active >= layer_count:
            raise r.fail(f"{where}: active layer {active} out of range (the take has {layer_count})", counts_at)
        base = _read_keyed_tracks(r, f"{name} (base)", bones)
        with _Converting(r, at, f"{where} base"):
            base_take = Take(name, base, start=take.start, duration=take.duration, loop=take.loop,
                             metadata=dict(take.metadata))
        layers = [_read_layer(r, f"take {name!r}", k, bones) for k in range(layer_count)]
        names = [layer.name for layer in layers]
        if len(set(names)) != len(names):
            raise r.fail(f"{where}: two layers have the same name", counts_at)
        take.layers = TakeLayers(base_take, layers, active if layers else 0)
    r.finish()


def _read_layer(r: _SectionReader, take: str, k: int, bones: set) -> LayerData:
    """Layer ``k`` of ``take`` (a label: "take 'walk'")."""
    at = r.pos
    name = r.string(f"{take} layer #{k} name")
    if not name:
        raise r.fail(f"{take} layer #{k}: a layer needs a non-empty name", at)
    where = f"{take} layer {name!r}"
    values_at = r.pos
    weight, start, end, falloff, mute, solo = r.unpack("ddddBB", f"{where} weight, range, falloff, mute, solo")
    if not np.isfinite(weight):
        raise r.fail(f"{where}: weight {weight} is not finite", values_at)
    if np.isnan(start) or start == np.inf:
        raise r.fail(f"{where}: range start {start} is not valid", values_at + 8)
    if np.isnan(end) or end == -np.inf or end < start:
        raise r.fail(f"{where}: range end {end} is not valid (range starts at {start})", values_at + 16)
    if not (np.isfinite(falloff) and falloff >= 0):
        raise r.fail(f"{where}: falloff {falloff} must be finite and >= 0", values_at + 24)
    for flag, value, offset in (("mute", mute, values_at + 32), ("solo", solo, values_at + 33)):
        if value > 1:
            raise r.fail(f"{where}: {flag} flag {value} (0 or 1 allowed)", offset)
    times = r.array(f"{where} times", _FLOAT_CODES, ())
    _increasing(r, times, r.last_offset, f"{where}: key times")
    times = np.array(times, dtype=np.float64)
    track_count = r.u32(f"{where} track count")
    _min_size(r, track_count, 5, f"tracks of {where}")
    tracks, seen = {}, set()
    for t in range(track_count):
        _at, bone, mask = _track_header(r, where, t, bones, seen)
        if mask & ~7 or not mask:
            raise r.fail(f"{where} bone {bone!r}: channel mask {mask:#x} (bits 1, 2, 4, at least one)", r.pos - 1)
        channels = {}
        for kind in CHANNELS:
            if mask & _CHANNEL_BITS[kind]:
                keys = r.array(f"{where} bone {bone!r} {kind}", _FLOAT_CODES, (CHANNEL_WIDTH[kind],))
                if len(keys) != len(times):
                    raise r.fail(f"{where} bone {bone!r} {kind}: {len(keys)} keys for {len(times)} key times",
                                 r.last_offset)
                channels[kind] = np.array(keys, dtype=np.float64)
        tracks[bone] = channels
    with _Converting(r, at, where):
        return LayerData(name, times, tracks, weight, bool(mute), bool(solo), start, end, falloff)
