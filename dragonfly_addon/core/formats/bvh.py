"""BVH (Biovision hierarchy) motion capture reader: text -> :class:`AnimatedModel` (skeleton + one take), no bpy.

Conventions match Blender's own BVH importer (details, reasons and the checks against it in ``docs/bvh.md``):

- ``OFFSET`` is the rest translation; rest rotations are identity.
- Rotation channels (degrees) compose in the order listed, intrinsically: ``Zrotation Xrotation Yrotation`` is
  ``R = Rz @ Rx @ Ry`` on column vectors.
- Position channels replace the offset (a missing axis is 0).
- Key ``i`` is at ``i * Frame Time``; channels are ``LINEAR``; quaternions are sign-continuous.
- More frame lines than ``Frames:`` says: every line that parses is read, with a :class:`BvhFrameCountWarning`
  naming both counts (Blender does the same); fewer lines than announced is an error naming the line.
- ``End Site`` blocks are skipped unless ``end_sites=True`` (then bones ``"<parent>_end"``).

Malformed input raises :class:`DragonflyFormatError` naming the line.
"""

from __future__ import annotations

import io
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..animation import Channel, Interpolation, Take, Track
from ..errors import DragonflyFormatError, DragonflyValidationError
from ..model import AnimatedModel
from ..skeleton import Skeleton
from ..transforms import euler_to_quat

CHANNEL_NAMES = ("Xposition", "Yposition", "Zposition", "Xrotation", "Yrotation", "Zrotation")
_TOKEN = re.compile(r"\S+")


@dataclass
class _Joint:
    name: str
    parent: int
    offset: np.ndarray
    line: int
    channels: list[str] = field(default_factory=list)
    first_column: int = 0
    end_site: bool = False


class _Tokens:
    """Whitespace-separated tokens with their 1-based line numbers."""

    def __init__(self, lines: list[str], source: str):
        self.items: list[tuple[str, int]] = []
        for number, line in enumerate(lines, start=1):
            self.items.extend((m.group(0), number) for m in _TOKEN.finditer(line))
        self.position = 0
        self.source = source

    def error(self, message: str, line: int | None = None) -> DragonflyFormatError:
        if line is None:
            line = self.items[min(self.position, len(self.items) - 1)][1] if self.items else 1
        return DragonflyFormatError(f"{self.source}: line {line}: {message}")

    def peek(self) -> tuple[str, int] | None:
        return self.items[self.position] if self.position < len(self.items) else None

    def next(self, expected: str) -> tuple[str, int]:
        if self.position >= len(self.items):
            last = self.items[-1][1] if self.items else 1
            raise self.error(f"unexpected end of file, expected {expected}", last)
        item = self.items[self.position]
        self.position += 1
        return item

    def expect(self, word: str) -> int:
        """The next token must be ``word`` (keywords compare case-insensitively, as Blender's importer does)."""
        token, line = self.next(repr(word))
        if token.lower() != word.lower():
            raise self.error(f"expected {word!r}, got {token!r}", line)
        return line

    def rest_of_line(self, line: int, what: str) -> str:
        """The tokens left on ``line``, joined by "_" (Blender's rule for joint names with spaces)."""
        words = []
        while (item := self.peek()) is not None and item[1] == line:
            words.append(self.next(what)[0])
        if not words:
            raise self.error(f"missing {what}", line)
        return "_".join(words)

    def number(self, what: str) -> float:
        token, line = self.next(what)
        try:
            value = float(token)
        except ValueError:
            raise self.error(f"{what}: {token!r} is not a number", line) from None
        if not np.isfinite(value):
            raise self.error(f"{what}: {token!r} is not finite", line)
        return value


def read_bvh(path: str | Path, end_sites: bool = False) -> AnimatedModel:
    """Read a ``.bvh`` file: an :class:`AnimatedModel` with a skeleton and one take named after the file."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise DragonflyFormatError(f"{path}: cannot read: {exc.strerror or exc}") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw[:exc.start].count(b"\n") + 1
        raise DragonflyFormatError(f"{path}: line {line}: not UTF-8 text (byte offset {exc.start})") from None
    return read_bvh_text(text, path.stem, end_sites=end_sites, source=str(path))


def read_bvh_text(text: str, name: str = "bvh", end_sites: bool = False, source: str | None = None) -> AnimatedModel:
    """Parse BVH ``text``; ``name`` names the model and its take, ``source`` (default ``name``) prefixes errors."""
    source = source or name
    lines = text.splitlines()
    motion_line = next((i for i, line in enumerate(lines) if line.strip().upper() == "MOTION"), None)
    if motion_line is None:
        raise DragonflyFormatError(f"{source}: line {len(lines) or 1}: no MOTION section")
    tokens = _Tokens(lines[:motion_line], source)
    joints = _parse_hierarchy(tokens)
    channel_count = sum(len(j.channels) for j in joints)
    frames, frame_time, values = _parse_motion(lines, motion_line, channel_count, source)

    kept = [i for i, j in enumerate(joints) if end_sites or not j.end_site]
    new_index = {old: new for new, old in enumerate(kept)}
    names = [joints[i].name for i in kept]
    parents = np.array([new_index[joints[i].parent] if joints[i].parent >= 0 else -1 for i in kept])
    offsets = np.array([joints[i].offset for i in kept]).reshape(-1, 3)
    try:
        skeleton = Skeleton(names, parents, rest_translations=offsets)
    except DragonflyValidationError as exc:
        raise DragonflyFormatError(f"{source}: {exc}") from None

    times = np.arange(frames, dtype=np.float64) * frame_time
    tracks = []
    for joint in (joints[i] for i in kept):
        if not joint.channels or frames == 0:
            continue
        block = values[:, joint.first_column:joint.first_column + len(joint.channels)]
        translation = rotation = None
        axes = [c[0] for c in joint.channels]
        positions = [k for k, c in enumerate(joint.channels) if c.endswith("position")]
        rotations = [k for k, c in enumerate(joint.channels) if c.endswith("rotation")]
        if positions:
            moved = np.zeros((frames, 3))
            for k in positions:
                moved[:, "XYZ".index(axes[k])] = block[:, k]
            translation = Channel(times, moved, Interpolation.LINEAR)
        if rotations:
            angles = np.zeros((frames, 3))
            for k in rotations:
                angles[:, "XYZ".index(axes[k])] = np.radians(block[:, k])
            listed = "".join(axes[k] for k in rotations)
            missing = "".join(a for a in "XYZ" if a not in listed)  # zero angle: its place does not matter
            # euler_to_quat's order names the axis applied first; listed channels apply right to left.
            order = (listed + missing)[::-1]
            quats = _continuous(euler_to_quat(angles, order))
            rotation = Channel(times, quats, Interpolation.LINEAR)
        tracks.append(Track(joint.name, translation=translation, rotation=rotation))
    take = Take(name, tracks, start=0.0, duration=float(times[-1]) if frames else 0.0,
                metadata={"source": "bvh", "frame_time": frame_time, "frames": frames})
    return AnimatedModel(skeleton=skeleton, geometry=None, takes=[take], name=name)


def _continuous(quats: np.ndarray) -> np.ndarray:
    """Flip quaternion signs so consecutive keys lie in the same hemisphere (same rotations, smoother arrays)."""
    if len(quats) < 2:
        return quats
    dots = np.einsum("ij,ij->i", quats[1:], quats[:-1])
    flips = np.concatenate([[0], np.cumsum(dots < 0)]) % 2
    return np.where(flips[:, None] == 1, -quats, quats)


def _parse_hierarchy(tokens: _Tokens) -> list[_Joint]:
    tokens.expect("HIERARCHY")
    joints: list[_Joint] = []
    column = 0
    item = tokens.peek()
    if item is None or item[0].upper() != "ROOT":
        raise tokens.error(f"expected 'ROOT', got {item[0] if item else 'end of hierarchy'!r}",
                           item[1] if item else None)
    while tokens.peek() is not None:  # several ROOTs make a forest
        keyword, line = tokens.next("ROOT")
        if keyword.upper() != "ROOT":
            raise tokens.error(f"expected 'ROOT' or 'MOTION', got {keyword!r}", line)
        column = _parse_joint(tokens, joints, line, column)
    _unique_names(joints)
    return joints


def _unique_names(joints: list[_Joint]) -> None:
    """Rename repeated joint names ``name.001``, ``name.002``... in file order, as Blender's importer does.

    Joints first, so that an End Site's made-up ``<parent>_end`` name never renames a real joint.
    """
    seen: set[str] = set()
    for joint in [j for j in joints if not j.end_site] + [j for j in joints if j.end_site]:
        if joint.name in seen:
            index = 1
            while f"{joint.name}.{index:03d}" in seen:
                index += 1
            joint.name = f"{joint.name}.{index:03d}"
        seen.add(joint.name)


_CANONICAL = {name.lower(): name for name in CHANNEL_NAMES}


def _parse_joint(tokens: _Tokens, joints: list[_Joint], line: int, column: int) -> int:
    """Parse one ROOT block (after its keyword) and everything inside it, with an explicit stack (no recursion)."""
    stack: list[int] = []
    pending = (tokens.rest_of_line(line, "joint name"), -1, line, False)
    while True:
        if pending is not None:
            name, parent, line, end_site = pending
            pending = None
            tokens.expect("{")
            tokens.expect("OFFSET")
            offset = np.array([tokens.number(f"joint {name!r} OFFSET") for _ in range(3)])
            joints.append(_Joint(name, parent, offset, line, end_site=end_site))
            stack.append(len(joints) - 1)
        current = joints[stack[-1]]
        if tokens.peek() is None:
            raise tokens.error(f"missing '}}' to close joint {current.name!r} (line {current.line})",
                               tokens.items[-1][1])
        keyword, kline = tokens.next("'}'")
        word = keyword.upper()
        if word == "CHANNELS":
            if current.end_site:
                raise tokens.error(f"End Site of {joints[current.parent].name!r} cannot have CHANNELS", kline)
            if current.channels:
                raise tokens.error(f"joint {current.name!r} has two CHANNELS lines", kline)
            count_token, cline = tokens.next("channel count")
            if not count_token.isdigit():
                raise tokens.error(f"joint {current.name!r}: channel count {count_token!r} is not a number", cline)
            for _ in range(int(count_token)):
                token, chline = tokens.next("channel name")
                channel = _CANONICAL.get(token.lower())
                if channel is None:
                    raise tokens.error(f"joint {current.name!r}: unknown channel {token!r}", chline)
                if channel in current.channels:
                    raise tokens.error(f"joint {current.name!r}: channel {token!r} listed twice", chline)
                current.channels.append(channel)
            current.first_column = column
            column += len(current.channels)
        elif word == "JOINT":
            if current.end_site:
                raise tokens.error("an End Site cannot have child joints (missing '}'?)", kline)
            pending = (tokens.rest_of_line(kline, "joint name"), stack[-1], kline, False)
        elif word == "END":
            if current.end_site:
                raise tokens.error("an End Site cannot have an End Site (missing '}'?)", kline)
            tokens.expect("Site")
            pending = (f"{current.name}_end", stack[-1], kline, True)
        elif keyword == "}":
            stack.pop()
            if not stack:
                return column
        elif word in ("ROOT", "MOTION"):
            raise tokens.error(f"missing '}}' to close joint {current.name!r} (line {current.line})", kline)
        else:
            raise tokens.error(f"unexpected {keyword!r} in joint {current.name!r}", kline)


class BvhFrameCountWarning(UserWarning):
    """A BVH file with more frame lines than its ``Frames:`` line announces (read as Blender reads it)."""


def _parse_motion(lines: list[str], motion_line: int, channel_count: int, source: str):
    """``(frames, frame_time, values (frames, channel_count))`` from the lines after ``MOTION``."""
    def header(index: int, label: str) -> str:
        if index >= len(lines):
            raise DragonflyFormatError(f"{source}: line {index + 1}: unexpected end of file, expected '{label}'")
        line = lines[index].strip()
        if not line.lower().startswith(label.lower()):
            raise DragonflyFormatError(f"{source}: line {index + 1}: expected '{label}', got {line[:40]!r}")
        return line[len(label):].strip()

    frames_text = header(motion_line + 1, "Frames:")
    if not frames_text.isdigit():
        raise DragonflyFormatError(f"{source}: line {motion_line + 2}: frame count {frames_text!r} is not an integer")
    frames = int(frames_text)
    time_text = header(motion_line + 2, "Frame Time:")
    try:
        frame_time = float(time_text)
    except ValueError:
        raise DragonflyFormatError(f"{source}: line {motion_line + 3}: frame time {time_text!r} is not a number") \
            from None
    if not np.isfinite(frame_time) or frame_time <= 0:
        raise DragonflyFormatError(f"{source}: line {motion_line + 3}: frame time {frame_time} must be positive")
    first = motion_line + 3
    body = lines[first:]
    while body and not body[-1].strip():
        body.pop()
    if frames == 0:
        if body:
            raise DragonflyFormatError(f"{source}: line {first + 1}: frame data after 'Frames: 0'")
        return 0, frame_time, np.zeros((0, channel_count))
    if len(body) < frames:
        raise DragonflyFormatError(
            f"{source}: line {first + len(body) + 1}: 'Frames: {frames}' but the file has {len(body)} frame "
            "lines")
    if len(body) > frames:
        # as Blender's importer: every further line that parses as a frame is a frame
        extra = 0
        for line in body[frames:]:
            words = line.split()
            try:
                ok = len(words) == channel_count and all(np.isfinite(float(w)) for w in words)
            except ValueError:
                ok = False
            if not ok:
                break
            extra += 1
        if frames + extra < len(body):
            raise DragonflyFormatError(
                f"{source}: line {first + frames + extra + 1}: not a frame of {channel_count} values after "
                f"the {frames + extra} frame lines ('Frames: {frames}')")
        warnings.warn(f"{source}: 'Frames: {frames}' but the file has {len(body)} frame lines; reading all "
                      f"{len(body)}, as Blender does", BvhFrameCountWarning, stacklevel=4)
        frames = len(body)
    if channel_count == 0:
        raise DragonflyFormatError(f"{source}: line {first + 1}: frame data but no joint has CHANNELS")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            values = np.loadtxt(io.StringIO("\n".join(body)), dtype=np.float64, ndmin=2, comments=None)
        ok = values.shape == (frames, channel_count)
    except ValueError:
        ok = False
    if not ok:
        _diagnose(body, first, channel_count, source)
        raise DragonflyFormatError(f"{source}: line {first + 1}: frame data does not form a {frames} x "
                                   f"{channel_count} table")
    bad = np.flatnonzero(~np.isfinite(values).all(axis=1))
    if len(bad):
        column = int(np.flatnonzero(~np.isfinite(values[bad[0]]))[0])
        raise DragonflyFormatError(f"{source}: line {first + bad[0] + 1}: value #{column + 1} is not finite")
    return frames, frame_time, values


def _diagnose(body: list[str], first: int, channel_count: int, source: str) -> None:
    """Error path only: find the first frame line with the wrong count or a non-number and raise naming it."""
    for number, line in enumerate(body, start=first + 1):
        words = line.split()
        if len(words) != channel_count:
            raise DragonflyFormatError(f"{source}: line {number}: {len(words)} values, but the hierarchy declares "
                                       f"{channel_count} channels")
        for column, word in enumerate(words, start=1):
            try:
                float(word)
            except ValueError:
                raise DragonflyFormatError(f"{source}: line {number}: value #{column} {word!r} is not a number") \
                    from None
