"""Bone mapping between two skeletons, for retargeting: by structure (chains from the hips) and by name.

Structure first: the hips are the bone that splits into three long branches (two legs and the spine); the legs'
thigh and shin are the two longest consecutive segments of their chains; the arms branch off the spine sideways,
their upper arm and forearm again the two longest segments; the neck and head continue the spine upwards. Names
then decide the side (``L``/``Left``/``_l``/``.L``; geometry, from the toes' forward direction, when names say
nothing), pair the remaining bones (twist bones, fingers, extras) whose normalised names agree, and are reported
where they disagree with the structure (CMU's ``LeftShoulder`` is an upper arm, Mixamo's a clavicle: structure
wins). An explicit map (a dict or a JSON file, target bone -> source bone or null) overrides everything.

Chains of different lengths (three spine bones onto five) map proportionally: several target bones may share one
source bone, which retargeting (model-space transfer) handles.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import DragonflyValidationError
from ..skeleton import Skeleton

#: prefixes naming schemes put before every bone (Mixamo, Rigify's deform bones, 3ds Max Biped, Character Creator,
#: VRoid's VRM bones, Unreal's "b_")
_PREFIXES = re.compile(r"^(mixamorig\d*[:_]|def[-_.]|org[-_.]|bip\d*[ _]?|cc_base_|j_bip_[clr]_|j_sec_|b_)",
                       re.IGNORECASE)
_SIDE_PATTERNS = (
    (re.compile(r"^(left|l)(?=[_.\- ]|[A-Z])"), 1), (re.compile(r"^(right|r)(?=[_.\- ]|[A-Z])"), -1),
    # at the end: after a separator (``_l``, ``.R``, `` Left``), or capitalised after the word (``armL``,
    # ``HandLeft``); a lowercase last letter is the word's own (``Shoulder``, ``Collar``, ``Pedal``)
    (re.compile(r"(?<=[_.\- ])(left|l)$", re.IGNORECASE), 1), (re.compile(r"(?<=[_.\- ])(right|r)$", re.IGNORECASE), -1),
    (re.compile(r"(?<=[a-z0-9])(Left|L)$"), 1), (re.compile(r"(?<=[a-z0-9])(Right|R)$"), -1),
    (re.compile(r"[_.\- ](l|left)[_.\- ]", re.IGNORECASE), 1), (re.compile(r"[_.\- ](r|right)[_.\- ]", re.IGNORECASE), -1),
    (re.compile(r"^(left)", re.IGNORECASE), 1), (re.compile(r"^(right)", re.IGNORECASE), -1),
)
_END_WORDS = re.compile(r"(end|nub|tip|top|site)\d*$", re.IGNORECASE)
_FINGERS = (("thumb", ("thumb",)), ("index", ("index", "pointer")), ("middle", ("middle",)),
            ("ring", ("ring",)), ("little", ("pinky", "little", "small", "pinkie")))


def split_name(name: str) -> tuple[int, str]:
    """``(side, base)``: side +1 left, -1 right, 0 none; base lowercased without prefix, side marker, separators.

    >>> split_name("mixamorig:LeftForeArm"), split_name("DEF-forearm.L"), split_name("lowerarm_r")
    ((1, 'forearm'), (1, 'forearm'), (-1, 'lowerarm'))
    """
    raw = _PREFIXES.sub("", name.strip())
    prefix_side = 0
    match = re.match(r"^j_bip_([lr])_", name.strip(), re.IGNORECASE)
    if match:
        prefix_side = 1 if match.group(1).lower() == "l" else -1
    side = prefix_side
    stripped = raw
    if not side:
        for pattern, value in _SIDE_PATTERNS:
            found = pattern.search(raw)
            if found:
                side = value
                stripped = raw[:found.start()] + " " + raw[found.end():]
                break
    base = re.sub(r"[^a-z0-9]", "", stripped.lower())
    return side, base


def _finger_of(base: str) -> str | None:
    for finger, words in _FINGERS:
        if any(word in base for word in words):
            return finger
    return None


@dataclass
class BoneMap:
    """A mapping ``target bone -> source bone`` and what the mapper found on the way.

    ``roles`` names what each mapped target bone is (``"hips"``, ``"left_upper_arm"``, ``"spine"``...);
    ``how`` says how it was found (``"structure"``, ``"name"``, ``"explicit"``); ``unmapped_target`` and
    ``unmapped_source`` list the bones left out; ``ambiguous`` holds one sentence per disagreement or guess.
    """

    mapping: dict[str, str] = field(default_factory=dict)
    roles: dict[str, str] = field(default_factory=dict)
    how: dict[str, str] = field(default_factory=dict)
    unmapped_target: list[str] = field(default_factory=list)
    unmapped_source: list[str] = field(default_factory=list)
    ambiguous: list[str] = field(default_factory=list)

    def to_json(self) -> str:
        return json.dumps(self.mapping, indent=1, sort_keys=True)

    def summary(self) -> str:
        return (f"{len(self.mapping)} mapped, {len(self.unmapped_target)} target bones unmapped, "
                f"{len(self.ambiguous)} ambiguous")


class _Shape:
    """A skeleton's structure: rest positions, children, subtree sizes, the roles found."""

    def __init__(self, skeleton: Skeleton):
        self.skeleton = skeleton
        self.names = skeleton.names
        self.positions = skeleton.rest_to_root()[:, :3, 3]
        self.children = [[] for _ in self.names]
        for i, p in enumerate(skeleton.parents.tolist()):
            if p >= 0:
                self.children[p].append(i)
        size = np.ones(len(self.names), dtype=np.int64)
        for i in range(len(self.names) - 1, -1, -1):
            p = skeleton.parents[i]
            if p >= 0:
                size[p] += size[i]
        self.size = size
        self.sides = [split_name(n)[0] for n in self.names]
        self.bases = [split_name(n)[1] for n in self.names]
        self.roles: dict[str, list[int]] = {}
        self.notes: list[str] = []
        self.up = np.array([0.0, 0.0, 1.0])
        self.left = np.array([1.0, 0.0, 0.0])

    def subtree(self, bone: int) -> list[int]:
        out, stack = [], [bone]
        while stack:
            b = stack.pop()
            out.append(b)
            stack.extend(self.children[b])
        return out

    def main_chain(self, bone: int) -> list[int]:
        """From ``bone`` down through the child with the largest subtree, to a leaf."""
        chain = [bone]
        while self.children[chain[-1]]:
            chain.append(max(self.children[chain[-1]], key=lambda c: (self.size[c], -c)))
        return chain

    def length(self, a: int, b: int) -> float:
        return float(np.linalg.norm(self.positions[b] - self.positions[a]))

    def find_hips(self) -> int | None:
        """The bone splitting into three long branches (two legs and the spine): the candidate whose third-longest
        branch (reach from the bone to its farthest joint) is longest. Counting bones instead would crown a chest
        whose arms carry fingers and whose head carries eyes and a jaw (VRM): legs have few bones but long reach.
        Branches of one bone do not count; a bone named hips/pelvis wins ties."""
        best, best_score = None, 0.0
        for bone in range(len(self.names)):
            reaches = sorted((self._reach(bone, c) for c in self.children[bone] if self.size[c] >= 2), reverse=True)
            if len(reaches) < 3:
                continue
            score = reaches[2]
            named = self.bases[bone] in ("hips", "hip", "pelvis")
            if score > best_score * (1 + 1e-9) or (abs(score - best_score) <= 1e-9 * score and named):
                best, best_score = bone, score
        return best

    def _reach(self, bone: int, child: int) -> float:
        return float(np.linalg.norm(self.positions[self.subtree(child)] - self.positions[bone], axis=-1).max())

    def analyse(self) -> None:
        hips = self.find_hips()
        if hips is None:
            self.notes.append("no hips found (no bone splits into legs and a spine)")
            return
        self.roles["hips"] = [hips]
        branches = sorted(self.children[hips], key=lambda c: -int(self.size[c]))
        spine_root, legs = branches[0], branches[1:3]
        leg_chains = [self.main_chain(b) for b in legs]
        feet = [self.positions[c[-1]] for c in leg_chains]
        up = self.positions[hips] - 0.5 * (feet[0] + feet[1])
        if np.linalg.norm(up) < 1e-12:
            up = self.positions[self.main_chain(spine_root)[-1]] - self.positions[hips]
        self.up = up / max(np.linalg.norm(up), 1e-300)
        leg_roles = [self._limb(c) for c in leg_chains]
        forward = np.zeros(3)
        for chain, roles in zip(leg_chains, leg_roles, strict=True):
            if "end" in roles and "after" in roles:
                forward += self.positions[roles["after"][0]] - self.positions[roles["end"][0]]
        forward -= self.up * np.dot(forward, self.up)
        if np.linalg.norm(forward) > 1e-9:
            left = np.cross(self.up, forward / np.linalg.norm(forward))
        else:  # glTF (Y up, facing +Z) and Blender (Z up, facing -Y) both put a character's left at +X
            left = np.array([1.0, 0.0, 0.0]) - self.up * self.up[0]
            if np.linalg.norm(left) < 1e-6:
                left = np.array([0.0, 1.0, 0.0]) - self.up * self.up[1]
            left /= np.linalg.norm(left)
            self.notes.append(f"{self.skeleton_label()}: no toes to tell forward; the character's left is taken "
                              "as +X")
        self.left = left
        self.leg_length = max(float(np.mean([np.linalg.norm(self.positions[hips] - f) for f in feet])), 1e-9)
        sides = self._sides(legs, "legs")
        for side, chain, roles in zip(sides, leg_chains, leg_roles, strict=True):
            prefix = "left_" if side > 0 else "right_"
            names = {"upper": "upper_leg", "lower": "lower_leg", "end": "foot", "after": "toes", "before": "hip"}
            for key, bones in roles.items():
                self.roles[prefix + names.get(key, key)] = bones
        self._spine(spine_root)

    def skeleton_label(self) -> str:
        return f"skeleton with root {self.names[0]!r}"

    def _sides(self, pair: list[int], what: str) -> list[int]:
        """+1 / -1 per branch of a left/right pair: by geometry (reach along the left axis), names as a check."""
        reach = []
        for branch in pair:
            offsets = self.positions[self.subtree(branch)] - self.positions[self.skeleton.parents[branch]]
            reach.append(float(np.mean(offsets @ self.left)))
        geometric = [1, -1] if reach[0] >= reach[1] else [-1, 1]
        named = [self._branch_side(b) for b in pair]
        if named[0] and named[1] and named[0] == -named[1]:
            if named != geometric:
                self.notes.append(f"{what}: names ({self.names[pair[0]]!r}, {self.names[pair[1]]!r}) disagree with "
                                  "the geometry about the sides; names used")
            return named
        return geometric

    def _branch_side(self, branch: int) -> int:
        votes = sum(self.sides[b] for b in self.subtree(branch))
        return int(np.sign(votes))

    def _limb(self, chain: list[int]) -> dict[str, list[int]]:
        """Roles along a limb: the two longest consecutive segments are the upper and lower bones (Blender's
        ``.001`` segments, Rigify's ``DEF-thigh.L.001``, join the bone before them)."""
        groups: list[list[int]] = []
        for bone in chain:
            if groups and re.search(r"\.\d{3}$", self.names[bone]):
                groups[-1].append(bone)
            else:
                groups.append([bone])
        if len(groups) < 3:
            return {"upper": groups[0], "lower": groups[1]} if len(groups) == 2 else {}
        lengths = [self.length(groups[i][0], groups[i + 1][0]) for i in range(len(groups) - 1)]
        k = max(range(len(lengths) - 1), key=lambda i: lengths[i] + lengths[i + 1])
        roles = {"upper": groups[k], "lower": groups[k + 1], "end": groups[k + 2][:1]}
        if k > 0:
            roles["before"] = [b for g in groups[:k] for b in g]
        if k + 3 < len(groups):
            roles["after"] = groups[k + 3][:1]
        after_end = groups[k + 2][1:] + [b for g in groups[k + 3:] for b in g][1:]
        if after_end:
            roles["after_end"] = after_end
        return roles

    def _arm(self, chain: list[int]) -> dict[str, list[int]]:
        """Roles along an arm: the hand is where the chain fans out into fingers (or its last bone); the two bone
        groups before it are the forearm and the upper arm (Blender's ``.001`` segments join their group); what
        comes before them is the shoulder (clavicle)."""
        hand = len(chain) - 1
        while hand > 0 and _END_WORDS.search(self.bases[chain[hand]]):
            hand -= 1
        for i, bone in enumerate(chain[:hand]):
            kids = [c for c in self.children[bone] if not re.search("twist|roll", self.bases[c])]
            if len(kids) >= 2 and i >= 2:
                hand = i
                break
        groups: list[list[int]] = []
        for bone in chain[:hand]:
            segment = re.search(r"\.\d{3}$", self.names[bone]) is not None
            if groups and segment:
                groups[-1].append(bone)
            else:
                groups.append([bone])
        roles = {"end": [chain[hand]]}
        if groups:
            roles["lower"] = groups[-1]
        if len(groups) >= 2:
            roles["upper"] = groups[-2]
        if len(groups) >= 3:
            roles["before"] = [b for g in groups[:-2] for b in g]
        return roles

    def _spine(self, spine_root: int) -> None:
        spine, arms, bone = [], {}, spine_root
        scale = 0.3 * self.leg_length
        while True:
            spine.append(bone)
            kids = self.children[bone]
            if not kids:
                break
            up_child = max(kids, key=lambda c: self._upness(bone, c))
            for kid in kids:
                if kid == up_child or self.size[kid] < 3:
                    continue
                offsets = self.positions[self.subtree(kid)] - self.positions[bone]
                if np.linalg.norm(offsets, axis=-1).max() > scale:  # an arm reaches far, T-pose or hanging
                    arms.setdefault(1 if float(np.mean(offsets @ self.left)) > 0 else -1, kid)
            if len(arms) == 2:
                break
            bone = up_child
        if len(arms) == 2:
            chest = spine[-1]
            head_chain = self.main_chain_up(max(self.children[chest], key=lambda c: self._upness(chest, c)))
        else:
            chest, head_chain = None, []
            self.notes.append(f"{self.skeleton_label()}: no arms found branching off the spine")
        self.roles["spine"] = spine
        if head_chain:
            head_at = next((i for i, b in enumerate(head_chain) if self.bases[b] == "head"), None)
            # a face rig (Rigify's ``face``, VRM's eyes and jaw) fans out of the head: the head is the fan, or its
            # parent when the fan starts where the parent does (Rigify's ``face`` sits on ``spine.006``)
            fan = next((i for i, b in enumerate(head_chain) if len(self.children[b]) >= 3), None)
            if head_at is None and fan is not None:
                head_at = fan
                if fan > 0 and self.length(head_chain[fan - 1], head_chain[fan]) < 1e-6 * self.leg_length:
                    head_at = fan - 1
                head_chain = head_chain[:head_at + 1]
            if head_at is None:
                head_at = len(head_chain) - 1
                if head_at > 0 and _END_WORDS.search(self.bases[head_chain[head_at]]):
                    head_at -= 1
            self.roles["neck"] = head_chain[:head_at]
            self.roles["head"] = [head_chain[head_at]]
            if head_at + 1 < len(head_chain):
                self.roles["head_end"] = head_chain[head_at + 1:]
        if chest is not None:
            pair = [arms[1], arms[-1]]
            sides = self._sides(pair, "arms")
            for side, root in zip(sides, pair, strict=True):
                prefix = "left_" if side > 0 else "right_"
                roles = self._arm(self.main_chain(root))
                names = {"upper": "upper_arm", "lower": "lower_arm", "end": "hand", "before": "shoulder"}
                for key, bones in roles.items():
                    if key in names:
                        self.roles[prefix + names[key]] = bones
                if "end" in roles:
                    self._fingers(prefix, roles["end"][0])

    def main_chain_up(self, bone: int) -> list[int]:
        chain = [bone]
        while self.children[chain[-1]]:
            here = chain[-1]
            chain.append(max(self.children[here], key=lambda c: self._upness(here, c)))
        return chain

    def _upness(self, bone: int, child: int) -> float:
        """How high ``child``'s subtree reaches above ``bone`` (the neck's beats the arms', T-pose or A-pose)."""
        height = (self.positions[self.subtree(child)] - self.positions[bone]) @ self.up
        return float(height.max()) + 1e-9 * float(self.size[child])

    def _fingers(self, prefix: str, hand: int) -> None:
        """Finger chains from the hand, through palm / metacarpal bones (Rigify's ``palm.01.L``, UE5's
        ``index_metacarpal_l``): those get their own role (``left_index_metacarpal``), so a finger's first phalanx
        pairs with the other rig's first phalanx whether or not either has metacarpals."""
        for kid in self.children[hand]:
            self._finger(prefix, kid, None)

    def _finger(self, prefix: str, bone: int, metacarpal: int | None) -> None:
        base = self.bases[bone]
        finger = _finger_of(base)
        if finger and (finger == "thumb" or not re.search("metacarpal|palm", base)):
            self.roles.setdefault(f"{prefix}{finger}", self.main_chain(bone))
            if metacarpal is not None and finger != "thumb":
                self.roles.setdefault(f"{prefix}{finger}_metacarpal", [metacarpal])
            return
        if metacarpal is None and (finger or re.search("metacarpal|palm|carpal", base)):
            main = max(self.children[bone], key=lambda c: (self.size[c], -c), default=None)
            for kid in self.children[bone]:
                self._finger(prefix, kid, bone if kid == main else None)


def _proportional(target: list[int], source: list[int]) -> list[tuple[int, int]]:
    """Pair two chains of bones end to end: first with first, last with last, the rest by relative position."""
    if not target or not source:
        return []
    if len(target) == 1:
        return [(target[0], source[0])]
    pairs = []
    for i, bone in enumerate(target):
        pairs.append((bone, source[round(i * (len(source) - 1) / (len(target) - 1))]))
    return pairs


def _load_explicit(explicit) -> dict:
    if explicit is None:
        return {}
    if isinstance(explicit, (str, Path)):
        path = Path(explicit)
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as error:
            raise DragonflyValidationError(f"bone map {path}: {error}") from None
        if isinstance(data, dict) and isinstance(data.get("mapping"), dict):
            data = data["mapping"]
        if not isinstance(data, dict):
            raise DragonflyValidationError(f"bone map {path}: expected an object of target bone -> source bone")
        return data
    return dict(explicit)


def bone_map(source: Skeleton, target: Skeleton, explicit=None) -> BoneMap:
    """Map ``target``'s bones onto ``source``'s (see the module docstring); ``explicit`` (dict or JSON file of
    ``target bone -> source bone``, ``None`` to leave a bone out) overrides what is found."""
    shapes = _Shape(source), _Shape(target)
    for shape in shapes:
        shape.analyse()
    src, tgt = shapes
    result = BoneMap()
    for label, shape in (("source", src), ("target", tgt)):
        result.ambiguous.extend(f"{label}: {note}" for note in shape.notes)
    taken_target: set[int] = set()
    for role, target_bones in tgt.roles.items():
        source_bones = src.roles.get(role)
        if not source_bones:
            continue
        for t, s in _proportional(target_bones, source_bones):
            if t in taken_target:
                continue
            taken_target.add(t)
            result.mapping[target.names[t]] = source.names[s]
            result.roles[target.names[t]] = role
            result.how[target.names[t]] = "structure"
    # names: pair what structure left, and report where a shared name means another thing
    source_by_key: dict[tuple[int, str], list[int]] = {}
    for i, (side, base) in enumerate(zip(src.sides, src.bases, strict=True)):
        source_by_key.setdefault((side, base), []).append(i)
    mapped_sources = set(result.mapping.values())
    role_of_source = {source.names[b]: role for role, bones in src.roles.items() for b in bones}
    for t, name in enumerate(target.names):
        candidates = source_by_key.get((tgt.sides[t], tgt.bases[t]), [])
        if len(candidates) != 1:
            if len(candidates) > 1:
                result.ambiguous.append(f"target {name!r}: several source bones share its name "
                                        f"({', '.join(source.names[c] for c in candidates)})")
            continue
        twin = source.names[candidates[0]]
        if name in result.mapping:
            if result.mapping[name] != twin:
                result.ambiguous.append(
                    f"target {name!r} ({result.roles[name]}) and source {twin!r} "
                    f"({role_of_source.get(twin, 'no role')}) share a name; structure maps {name!r} to "
                    f"{result.mapping[name]!r}")
            continue
        if twin in mapped_sources and twin in role_of_source:
            continue
        result.mapping[name] = twin
        result.roles[name] = role_of_source.get(twin, "named")
        result.how[name] = "name"
    for name, value in _load_explicit(explicit).items():
        if name not in target.names:
            raise DragonflyValidationError(f"bone map: target has no bone {name!r}")
        if value is None:
            result.mapping.pop(name, None)
            result.roles.pop(name, None)
            result.how[name] = "explicit"
            continue
        if value not in source.names:
            raise DragonflyValidationError(f"bone map: {name!r} -> {value!r}: source has no bone {value!r}")
        result.mapping[name] = str(value)
        result.how[name] = "explicit"
        result.roles.setdefault(name, "explicit")
    used = set(result.mapping.values())
    result.unmapped_target = [n for n in target.names if n not in result.mapping]
    result.unmapped_source = [n for n in source.names if n not in used]
    result.mapping = {n: result.mapping[n] for n in target.names if n in result.mapping}
    return result


def skeleton_roles(skeleton: Skeleton) -> dict[str, list[str]]:
    """The roles the structural analysis finds in one skeleton (``"hips"``, ``"left_foot"``...) -> bone names."""
    shape = _Shape(skeleton)
    shape.analyse()
    return {role: [skeleton.names[b] for b in bones] for role, bones in shape.roles.items()}


def skeleton_axes(skeleton: Skeleton) -> tuple[np.ndarray, np.ndarray]:
    """The rest skeleton's ``(up, left)`` model-space unit vectors as the structural analysis sees them (up from
    the feet to the hips, forward from the feet to the toes)."""
    shape = _Shape(skeleton)
    shape.analyse()
    return shape.up, shape.left
