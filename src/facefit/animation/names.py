"""Expression names across spellings: ARKit, Apple Live Link Face and ICT-FaceKit.

Three spellings of the same 52 ARKit blendshapes are common:

==========================  ======================  ====================================
spelling                    example                 used by
==========================  ======================  ====================================
ARKit camelCase             ``eyeBlinkLeft``        Apple ARKit, most glTF/VRM rigs
Live Link Face PascalCase   ``EyeBlinkLeft``        Epic's Live Link Face CSV exports
ICT-style ``_L``/``_R``     ``eyeBlink_L``          ICT-FaceKit (53 names), many rigs
==========================  ======================  ====================================

``Left``/``Right`` and ``_L``/``_R`` mean the **subject's** left and right (ARKit's
``eyeBlinkLeft`` closes the left eye of the tracked person; ICT's left eyeball sits at +X,
the subject's left). ``jawLeft``, ``jawRight``, ``mouthLeft`` and ``mouthRight`` are
directions, not sides, and keep their names in every spelling.

ICT splits two ARKit shapes by side (``browInnerUp`` → ``browInnerUp_L`` +
``browInnerUp_R``, ``cheekPuff`` → ``cheekPuff_L`` + ``cheekPuff_R``) and has no
``tongueOut``. :func:`name_map` handles these: a one-sided source drives both sides of the
target (copy), two sides drive a one-sided target (mean).
"""

from __future__ import annotations

import dataclasses
import logging
import re
from collections.abc import Sequence

import numpy as np

log = logging.getLogger(__name__)

#: The 52 ARKit blendshape names in the order of Live Link Face CSV files (and of Unreal's
#: ``EARFaceBlendShape``).
ARKIT_NAMES: tuple[str, ...] = (
    "eyeBlinkLeft", "eyeLookDownLeft", "eyeLookInLeft", "eyeLookOutLeft", "eyeLookUpLeft",
    "eyeSquintLeft", "eyeWideLeft",
    "eyeBlinkRight", "eyeLookDownRight", "eyeLookInRight", "eyeLookOutRight", "eyeLookUpRight",
    "eyeSquintRight", "eyeWideRight",
    "jawForward", "jawLeft", "jawRight", "jawOpen",
    "mouthClose", "mouthFunnel", "mouthPucker", "mouthLeft", "mouthRight",
    "mouthSmileLeft", "mouthSmileRight", "mouthFrownLeft", "mouthFrownRight",
    "mouthDimpleLeft", "mouthDimpleRight", "mouthStretchLeft", "mouthStretchRight",
    "mouthRollLower", "mouthRollUpper", "mouthShrugLower", "mouthShrugUpper",
    "mouthPressLeft", "mouthPressRight", "mouthLowerDownLeft", "mouthLowerDownRight",
    "mouthUpperUpLeft", "mouthUpperUpRight",
    "browDownLeft", "browDownRight", "browInnerUp", "browOuterUpLeft", "browOuterUpRight",
    "cheekPuff", "cheekSquintLeft", "cheekSquintRight",
    "noseSneerLeft", "noseSneerRight",
    "tongueOut",
)

#: The same names as Live Link Face CSV headers spell them.
LIVE_LINK_NAMES: tuple[str, ...] = tuple(n[0].upper() + n[1:] for n in ARKIT_NAMES)

#: Non-blendshape columns of a Live Link Face CSV: head and eye rotations.
LIVE_LINK_POSE_NAMES: tuple[str, ...] = (
    "HeadYaw", "HeadPitch", "HeadRoll",
    "LeftEyeYaw", "LeftEyePitch", "LeftEyeRoll",
    "RightEyeYaw", "RightEyePitch", "RightEyeRoll",
)

#: The 53 expression names of the ICT Face Model Light, in the model's order.
ICT_NAMES: tuple[str, ...] = (
    "browDown_L", "browDown_R", "browInnerUp_L", "browInnerUp_R", "browOuterUp_L",
    "browOuterUp_R", "cheekPuff_L", "cheekPuff_R", "cheekSquint_L", "cheekSquint_R",
    "eyeBlink_L", "eyeBlink_R", "eyeLookDown_L", "eyeLookDown_R", "eyeLookIn_L",
    "eyeLookIn_R", "eyeLookOut_L", "eyeLookOut_R", "eyeLookUp_L", "eyeLookUp_R",
    "eyeSquint_L", "eyeSquint_R", "eyeWide_L", "eyeWide_R", "jawForward", "jawLeft",
    "jawOpen", "jawRight", "mouthClose", "mouthDimple_L", "mouthDimple_R", "mouthFrown_L",
    "mouthFrown_R", "mouthFunnel", "mouthLeft", "mouthLowerDown_L", "mouthLowerDown_R",
    "mouthPress_L", "mouthPress_R", "mouthPucker", "mouthRight", "mouthRollLower",
    "mouthRollUpper", "mouthShrugLower", "mouthShrugUpper", "mouthSmile_L", "mouthSmile_R",
    "mouthStretch_L", "mouthStretch_R", "mouthUpperUp_L", "mouthUpperUp_R", "noseSneer_L",
    "noseSneer_R",
)

# ARKit shapes whose trailing Left/Right is a direction of motion, not a side of the face.
_DIRECTIONAL = frozenset({"jawleft", "jawright", "mouthleft", "mouthright"})
_SIDE_SUFFIX = re.compile(r"^(?P<base>.+?)(?:[_.\- ]?(?P<word>left|right)|[_.](?P<letter>[lr]))$",
                          re.IGNORECASE)


@dataclasses.dataclass(frozen=True)
class NameKey:
    """A spelling-independent key: lower-case base name and side (``"L"``, ``"R"``, ``""``)."""

    base: str
    side: str


def name_key(name: str) -> NameKey:
    """The spelling-independent key of an expression name.

    ``eyeBlinkLeft``, ``EyeBlinkLeft``, ``eyeBlink_L`` and ``eyeblink_l`` all give
    ``NameKey("eyeblink", "L")``; ``jawLeft`` gives ``NameKey("jawleft", "")``.
    """
    lower = name.strip().lower()
    if lower in _DIRECTIONAL:
        return NameKey(lower, "")
    match = _SIDE_SUFFIX.match(lower)
    if match is None:
        return NameKey(lower, "")
    side = (match.group("word") or match.group("letter"))[0].upper()
    return NameKey(match.group("base").rstrip("_.- "), side)


def to_arkit(name: str) -> str | None:
    """The ARKit camelCase spelling of ``name``, or ``None`` when it is not an ARKit shape.

    One side of a shape ARKit does not split (``browInnerUp_L``) maps to the unsplit
    ARKit name (``browInnerUp``).
    """
    key = name_key(name)
    return _ARKIT_BY_KEY.get(key) or _ARKIT_BY_KEY.get(NameKey(key.base, ""))


def to_ict(name: str) -> tuple[str, ...]:
    """The ICT names that ``name`` (any spelling) drives; ``()`` when ICT has no match.

    ``eyeBlinkLeft`` → ``("eyeBlink_L",)``; ``browInnerUp`` → ``("browInnerUp_L",
    "browInnerUp_R")``; ``tongueOut`` → ``()``.
    """
    return tuple(ICT_NAMES[j] for j in np.flatnonzero(name_map([name], ICT_NAMES).matrix[:, 0]))


def to_live_link(name: str) -> str | None:
    """The Live Link Face (PascalCase) spelling of ``name``, or ``None``."""
    arkit = to_arkit(name)
    return None if arkit is None else arkit[0].upper() + arkit[1:]


_ARKIT_BY_KEY = {name_key(n): n for n in ARKIT_NAMES}


@dataclasses.dataclass(frozen=True)
class NameMap:
    """How source weights become target weights: ``target = source @ matrix.T``.

    Attributes
    ----------
    matrix : (n_target, n_source) float64
        Mixing weights; a row sums to 1 where the target has a source, else it is zero.
    source_names, target_names : list of str
    pairs : list of (str, str)
        Every (source, target) link, in target order.
    unmapped : list of str
        Source names that drive no target (reported, never silently dropped).
    missing : list of str
        Target names no source drives (they stay at zero weight).
    """

    matrix: np.ndarray
    source_names: list[str]
    target_names: list[str]
    pairs: list[tuple[str, str]]
    unmapped: list[str]
    missing: list[str]

    def apply(self, weights: np.ndarray) -> np.ndarray:
        """Map ``(T, n_source)`` weights to ``(T, n_target)``."""
        return np.asarray(weights, dtype=np.float64) @ self.matrix.T

    @property
    def is_identity(self) -> bool:
        """True when every target is exactly one source, in the same order."""
        n = len(self.target_names)
        return self.matrix.shape == (n, n) and bool(np.array_equal(self.matrix, np.eye(n)))


def name_map(source_names: Sequence[str], target_names: Sequence[str]) -> NameMap:
    """Match expression names between two spellings.

    Rules, in order, for each target name:

    1. a source with exactly the same name;
    2. a source with the same :func:`name_key` (case and spelling of the side ignored);
    3. a one-sided target (``browInnerUp_L``) takes an unsplit source (``browInnerUp``);
    4. an unsplit target (``browInnerUp``) takes the mean of both sided sources.

    Parameters
    ----------
    source_names, target_names : sequence of str
        Names must be unique within each list.

    Returns
    -------
    NameMap
    """
    from facefit.errors import InvalidInputError

    source = [str(n) for n in source_names]
    target = [str(n) for n in target_names]
    for what, names in (("source", source), ("target", target)):
        if len(set(names)) != len(names):
            dupes = sorted({n for n in names if names.count(n) > 1})
            raise InvalidInputError(f"duplicate {what} expression names: {dupes}")
    exact = {n: i for i, n in enumerate(source)}
    by_key: dict[NameKey, int] = {}
    for i, n in enumerate(source):
        by_key.setdefault(name_key(n), i)

    matrix = np.zeros((len(target), len(source)))
    for j, name in enumerate(target):
        key = name_key(name)
        if name in exact:
            matrix[j, exact[name]] = 1.0
        elif key in by_key:
            matrix[j, by_key[key]] = 1.0
        elif key.side and NameKey(key.base, "") in by_key:
            matrix[j, by_key[NameKey(key.base, "")]] = 1.0
        elif not key.side:
            sides = [by_key[k] for k in (NameKey(key.base, "L"), NameKey(key.base, "R"))
                     if k in by_key]
            if len(sides) == 2:
                matrix[j, sides] = 0.5
    pairs = [(source[i], target[j]) for j, i in zip(*np.nonzero(matrix), strict=True)]
    unmapped = [source[i] for i in np.flatnonzero(~matrix.any(axis=0))]
    missing = [target[j] for j in np.flatnonzero(~matrix.any(axis=1))]
    return NameMap(matrix, source, target, pairs, unmapped, missing)
