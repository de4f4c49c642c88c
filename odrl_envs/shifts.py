"""Pure XML transforms: gymnasium's shipped robot XML + a :class:`~odrl_envs.tasks.Shift` -> XML text.

Everything edits gymnasium's own local-coordinate files (never ODRL's global-coordinate ones, which
MuJoCo >= 2.3.4 refuses). The rules reproduce ODRL's 80 target worlds exactly (see
``shared/specs/odrl_mujoco.md``) and extend to arbitrary factors and combinations:

* gravity: the option's gravity vector x k (timestep and integrator untouched);
* friction: every friction value *written* in the XML (default-class geom friction and explicit
  geom frictions) x k. This single rule is ODRL's for all four robots: HalfCheetah and Ant scale
  only their default class (floor included), Walker2d its default class plus every robot geom,
  and Hopper (no default-class friction) only the robot geoms' first component, so Hopper's floor
  keeps MuJoCo's built-in (1, 0.005, 0.0001);
* kinematic: ``new = a + f * (old - a)`` per range bound, a = the point of the range nearest 0
  (so the Ant ankles keep their inner bound);
* morph: per robot part, see ``_MORPHS``. HalfCheetah's ``settotalmass`` stays in the compiler
  element, so MuJoCo re-normalizes the masses *after* the geometry edits, as in ODRL.
"""

from __future__ import annotations

import hashlib
import math
import os
import xml.etree.ElementTree as ET
from collections.abc import Callable, Sequence
from functools import cache, lru_cache

import gymnasium

from odrl_envs.tasks import KINEMATIC_JOINTS, MORPH_FACTORS, MORPH_TORSO_RADIUS, Shift, check_robot

ASSETS_DIR = os.path.join(os.path.dirname(gymnasium.__file__), "envs", "mujoco", "assets")

#: gymnasium asset of each robot's source world (Walker2d: walker2d.xml, not walker2d_v5.xml).
BASE_XML_FILES = {
    "HalfCheetah": "half_cheetah.xml",
    "Hopper": "hopper.xml",
    "Walker2d": "walker2d.xml",
    "Ant": "ant.xml",
}

_DEFAULT_GRAVITY = (0.0, 0.0, -9.81)


def base_xml_path(robot: str) -> str:
    """Absolute path of gymnasium's XML for `robot`'s source world."""
    return os.path.join(ASSETS_DIR, BASE_XML_FILES[check_robot(robot)])


@cache
def base_xml_text(robot: str) -> str:
    """The text of gymnasium's XML for `robot` (read once per process)."""
    with open(base_xml_path(robot), encoding="utf-8") as f:
        return f.read()


# ----------------------------------------------------------------------------- helpers


def _nums(text: str) -> list[float]:
    return [float(x) for x in text.split()]


def _fmt(values: Sequence[float]) -> str:
    # 17 significant digits round-trip a double exactly; no trailing noise for short values.
    return " ".join(format(float(v), ".17g") for v in values)


class _Doc:
    """A parsed robot XML with name lookups and world positions of (unrotated) bodies."""

    def __init__(self, robot: str, text: str):
        self.robot = robot
        self.root = ET.fromstring(text)
        self.parent = {c: p for p in self.root.iter() for c in p}

    def named(self, tag: str, name: str) -> ET.Element:
        for el in self.root.iter(tag):
            if el.get("name") == name:
                return el
        raise ValueError(
            f"{self.robot} XML has no <{tag} name={name!r}>; gymnasium's asset is not the "
            "expected one (check the gymnasium version)"
        )

    def body_world_pos(self, el: ET.Element) -> list[float]:
        """World position at qpos0 of the body holding (or being) `el`; bodies must be unrotated."""
        body = el if el.tag == "body" else self.parent[el]
        pos = [0.0, 0.0, 0.0]
        while body is not None and body.tag == "body":
            if any(body.get(a) for a in ("quat", "axisangle", "euler", "xyaxes", "zaxis")):
                raise ValueError(f"body {body.get('name')!r} is rotated; this rule needs unrotated bodies")
            p = _nums(body.get("pos", "0 0 0"))
            pos = [a + b for a, b in zip(pos, p)]
            body = self.parent.get(body)
        return pos

    def text(self) -> str:
        return ET.tostring(self.root, encoding="unicode")


def _capsule_axis(geom: ET.Element) -> list[float]:
    """Unit axis (local) of a capsule given by pos/size and an optional quat."""
    for a in ("axisangle", "euler", "xyaxes", "zaxis", "fromto"):
        if geom.get(a) is not None:
            raise ValueError(f"geom {geom.get('name')!r} uses {a!r}; expected pos/size/quat")
    w, x, y, z = _nums(geom.get("quat", "1 0 0 0"))
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    # Rotation of the z axis by the unit quaternion.
    return [2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)]


def _capsule_ends(geom: ET.Element) -> tuple[list[float], list[float]]:
    """The two cap centers (local) of a pos/size(/quat) capsule, in the -axis, +axis order."""
    u = _capsule_axis(geom)
    c = _nums(geom.get("pos", "0 0 0"))
    h = _nums(geom.get("size"))[1]
    return [ci - h * ui for ci, ui in zip(c, u)], [ci + h * ui for ci, ui in zip(c, u)]


def _set_capsule(geom: ET.Element, a: Sequence[float], b: Sequence[float], radius: float) -> None:
    """Place a pos/size(/quat) capsule between cap centers a and b, keeping its orientation."""
    u = _capsule_axis(geom)
    d = [bi - ai for ai, bi in zip(a, b)]
    length = math.sqrt(sum(x * x for x in d))
    cross = [d[1] * u[2] - d[2] * u[1], d[2] * u[0] - d[0] * u[2], d[0] * u[1] - d[1] * u[0]]
    if length <= 0 or math.sqrt(sum(x * x for x in cross)) > 1e-9 * max(length, 1.0):
        raise ValueError(f"new ends of geom {geom.get('name')!r} are not along its axis")
    geom.set("pos", _fmt([(ai + bi) / 2 for ai, bi in zip(a, b)]))
    geom.set("size", _fmt([radius, length / 2]))


def _lerp(p: Sequence[float], q: Sequence[float], t: float) -> list[float]:
    """p + t * (q - p)."""
    return [pi + t * (qi - pi) for pi, qi in zip(p, q)]


# ----------------------------------------------------------------------------- rules


def scale_gravity(doc: _Doc, k: float) -> None:
    """option gravity x k; the option's timestep and integrator stay as they are."""
    opt = doc.root.find("option")
    if opt is None:
        opt = ET.SubElement(doc.root, "option")
    g = _nums(opt.get("gravity", _fmt(_DEFAULT_GRAVITY)))
    opt.set("gravity", _fmt([k * x for x in g]))


def scale_friction(doc: _Doc, k: float) -> None:
    """Every written geom friction (default classes and geoms) x k, component-wise."""
    n = 0
    for geom in doc.root.iter("geom"):  # includes <default><geom .../> elements
        if geom.get("friction") is not None:
            geom.set("friction", _fmt([k * x for x in _nums(geom.get("friction"))]))
            n += 1
    if n == 0:
        raise ValueError(f"{doc.robot} XML has no friction attribute to scale")


def shrink_joint_range(doc: _Doc, joint: str, f: float) -> None:
    """Joint range bounds move toward a (the point of the range nearest 0) by factor f."""
    el = doc.named("joint", joint)
    if el.get("range") is None:
        raise ValueError(f"joint {joint!r} of {doc.robot} has no range to shrink")
    lo, hi = _nums(el.get("range"))
    a = 0.0 if lo <= 0.0 <= hi else (lo if abs(lo) < abs(hi) else hi)
    el.set("range", _fmt([a + f * (lo - a), a + f * (hi - a)]))


# Morph rules: (doc, level) -> None.

# HalfCheetah thigh: the cap-center end points (body frame) of ODRL's rebuilt segments.
_CHEETAH_THIGH_ENDS = {
    "bthigh": {"easy": (0.11, 0.0, -0.11), "medium": (0.08, 0.0, -0.08), "hard": (0.02, 0.0, -0.02)},
    "fthigh": {"easy": (-0.09, 0.0, -0.1), "medium": (-0.07, 0.0, -0.08), "hard": (-0.04, 0.0, -0.05)},
}
# ... and the shins, replaced the same way at every level.
_CHEETAH_SHIN_ENDS = {"bshin": (-0.13, 0.0, -0.15), "fshin": (0.11, 0.0, -0.13)}
_CHEETAH_CHILD = {"bthigh": "bshin", "fthigh": "fshin", "bshin": "bfoot", "fshin": "ffoot"}


def _cheetah_segment(doc: _Doc, name: str, end: Sequence[float]) -> None:
    geom = doc.named("geom", name)
    radius = _nums(geom.get("size"))[0]
    for a in ("axisangle", "pos", "quat", "euler"):
        geom.attrib.pop(a, None)
    geom.set("fromto", _fmt([0.0, 0.0, 0.0, *end]))
    geom.set("size", _fmt([radius]))
    doc.named("body", _CHEETAH_CHILD[name]).set("pos", _fmt(end))  # keep the limb connected


def _morph_cheetah_thigh(doc: _Doc, level: str) -> None:
    for name, ends in _CHEETAH_THIGH_ENDS.items():
        _cheetah_segment(doc, name, ends[level])
    for name, end in _CHEETAH_SHIN_ENDS.items():
        _cheetah_segment(doc, name, end)


def _morph_cheetah_torso(doc: _Doc, level: str) -> None:
    f = MORPH_FACTORS[("HalfCheetah", "torso")][level]
    torso = doc.named("geom", "torso")
    ft = _nums(torso.get("fromto"))
    old_tip = max(ft[0], ft[3])
    torso.set("fromto", _fmt([f * x for x in ft]))  # shrinks about the torso center (0)
    head = doc.named("geom", "head")
    hp = _nums(head.get("pos"))
    hp[0] += f * old_tip - old_tip  # the head keeps its offset from the front tip
    head.set("pos", _fmt(hp))
    for leg in ("bthigh", "fthigh"):  # the legs stay attached at the torso ends
        body = doc.named("body", leg)
        body.set("pos", _fmt([f * x for x in _nums(body.get("pos"))]))


def _morph_torso_grow(robot: str) -> Callable[[_Doc, str], None]:
    def rule(doc: _Doc, level: str) -> None:
        lf, rf = MORPH_FACTORS[(robot, "torso")][level], MORPH_TORSO_RADIUS[level]
        geom = doc.named("geom", "torso_geom")
        lo, hi = sorted(_capsule_ends(geom), key=lambda p: p[2])
        r = _nums(geom.get("size"))[0]
        _set_capsule(geom, lo, _lerp(lo, hi, lf), r * rf)  # bottom (the hip) stays

    return rule


def _morph_hopper_foot(doc: _Doc, level: str) -> None:
    f = MORPH_FACTORS[("Hopper", "foot")][level]
    geom = doc.named("geom", "foot_geom")
    anchor = _nums(doc.named("joint", "foot_joint").get("pos"))
    a, b = _capsule_ends(geom)
    r = _nums(geom.get("size"))[0]
    _set_capsule(geom, _lerp(anchor, a, f), _lerp(anchor, b, f), r * f)  # about the ankle


def _morph_walker_leg(doc: _Doc, level: str) -> None:
    knee_z = MORPH_FACTORS[("Walker2d", "leg")][level]  # world height of the knee
    for side in ("", "_left"):
        thigh = doc.named("geom", f"thigh{side}_geom")
        tz = doc.body_world_pos(thigh)[2]
        top, bottom = sorted(_capsule_ends(thigh), key=lambda p: -p[2])
        _set_capsule(thigh, top, [bottom[0], bottom[1], knee_z - tz], _nums(thigh.get("size"))[0])
        leg = doc.named("geom", f"leg{side}_geom")
        lz = doc.body_world_pos(leg)[2]
        top, bottom = sorted(_capsule_ends(leg), key=lambda p: -p[2])
        _set_capsule(leg, [top[0], top[1], knee_z - lz], bottom, _nums(leg.get("size"))[0])
        joint = doc.named("joint", f"leg{side}_joint")
        jp = _nums(joint.get("pos"))
        joint.set("pos", _fmt([jp[0], jp[1], knee_z - lz]))


_ANT_ANKLES = {
    "alllegs": ("left_ankle_geom", "right_ankle_geom", "third_ankle_geom", "fourth_ankle_geom"),
    "halflegs": ("left_ankle_geom", "right_ankle_geom"),
}


def _morph_ant(part: str) -> Callable[[_Doc, str], None]:
    def rule(doc: _Doc, level: str) -> None:
        f = MORPH_FACTORS[("Ant", part)][level]
        for name in _ANT_ANKLES[part]:
            geom = doc.named("geom", name)
            ft = _nums(geom.get("fromto"))
            geom.set("fromto", _fmt(ft[:3] + _lerp(ft[:3], ft[3:], f)))  # the start stays

    return rule


_MORPHS: dict[tuple[str, str], Callable[[_Doc, str], None]] = {
    ("HalfCheetah", "thigh"): _morph_cheetah_thigh,
    ("HalfCheetah", "torso"): _morph_cheetah_torso,
    ("Hopper", "foot"): _morph_hopper_foot,
    ("Hopper", "torso"): _morph_torso_grow("Hopper"),
    ("Walker2d", "leg"): _morph_walker_leg,
    ("Walker2d", "torso"): _morph_torso_grow("Walker2d"),
    ("Ant", "alllegs"): _morph_ant("alllegs"),
    ("Ant", "halflegs"): _morph_ant("halflegs"),
}


# ----------------------------------------------------------------------------- entry points


@lru_cache(maxsize=512)
def shifted_xml(robot: str, shift: Shift) -> str:
    """The XML text of `robot`'s world under `shift` (validated). Identity -> gymnasium's text."""
    robot = check_robot(robot)
    shift.validate(robot)
    if shift.is_identity:
        return base_xml_text(robot)
    doc = _Doc(robot, base_xml_text(robot))
    for part, level in shift.morph:
        _MORPHS[(robot, part)](doc, level)
    for part, f in shift.kinematic:
        for joint in KINEMATIC_JOINTS[robot][part]:
            shrink_joint_range(doc, joint, f)
    if shift.friction not in (None, 1.0):
        scale_friction(doc, shift.friction)
    if shift.gravity not in (None, 1.0):
        scale_gravity(doc, shift.gravity)
    return doc.text()


def xml_digest(text: str) -> str:
    """Content hash used to name cached XML files (sha256, hex)."""
    return hashlib.sha256(text.encode("utf-8")).hexdigest()
