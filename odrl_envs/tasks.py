"""The task catalogue: robot x shift kind x part x level -> a frozen, declarative spec.

Nothing here touches MuJoCo. A :class:`Shift` says *what* changes (gravity factor, friction
factor, joint-range shrink factors per joint group, morphology level per body part); the XML
transforms in :mod:`odrl_envs.shifts` say *how*.

Canonical ids::

    {Robot}-source
    {Robot}-gravity-{k}           k in 0.1, 0.5, 2.0, 5.0
    {Robot}-friction-{k}
    {Robot}-kinematic-{part}-{level}   level in easy, medium, hard
    {Robot}-morph-{part}-{level}

ODRL's spelling is the lower-case id (``halfcheetah-gravity-0.5``,
``hopper-kinematic-legjnt-easy``); :func:`resolve_task_id` maps either to the canonical id.

This module is callable: ``odrl_envs.tasks()`` is :func:`list_tasks` (the package exports the
module under that name, so ``odrl_envs.tasks.resolve_task_id`` keeps working too).
"""

from __future__ import annotations

import difflib
import math
import sys
import types
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from functools import lru_cache

ROBOTS: tuple[str, ...] = ("HalfCheetah", "Hopper", "Walker2d", "Ant")
KINDS: tuple[str, ...] = ("source", "gravity", "friction", "kinematic", "morph")

#: The fixed friction / gravity factors of the ODRL benchmark, with their id spelling.
FACTOR_LEVELS: tuple[str, ...] = ("0.1", "0.5", "2.0", "5.0")
#: Kinematic and morph levels.
LEVELS: tuple[str, ...] = ("easy", "medium", "hard")
#: Joint-range shrink factor per kinematic level (all robots).
KINEMATIC_FACTORS: Mapping[str, float] = {"easy": 0.8, "medium": 0.5, "hard": 0.2}

#: Kinematic part -> the joints whose range shrinks.
KINEMATIC_JOINTS: Mapping[str, Mapping[str, tuple[str, ...]]] = {
    "HalfCheetah": {"thighjnt": ("bthigh", "fthigh"), "footjnt": ("bfoot", "ffoot")},
    "Hopper": {"legjnt": ("leg_joint",), "footjnt": ("foot_joint",)},
    "Walker2d": {
        "thighjnt": ("thigh_joint", "thigh_left_joint"),
        "footjnt": ("foot_joint", "foot_left_joint"),
    },
    "Ant": {
        "hipjnt": ("hip_1", "hip_2", "hip_3", "hip_4"),
        "anklejnt": ("ankle_1", "ankle_2", "ankle_3", "ankle_4"),
    },
}

#: Morph parts of each robot (ODRL's), in id order.
MORPH_PARTS: Mapping[str, tuple[str, ...]] = {
    "HalfCheetah": ("thigh", "torso"),
    "Hopper": ("foot", "torso"),
    "Walker2d": ("leg", "torso"),
    "Ant": ("alllegs", "halflegs"),
}

#: The number that defines each morph level, where one number does (see shifts.py for its use).
#: Hopper/Walker2d torso: segment-length factor (the radius factor is MORPH_TORSO_RADIUS);
#: Walker2d leg: the knee's height in the world (m); HalfCheetah thigh is a table (no factor).
MORPH_FACTORS: Mapping[tuple[str, str], Mapping[str, float]] = {
    ("HalfCheetah", "torso"): {"easy": 0.8, "medium": 0.5, "hard": 0.2},
    ("Hopper", "foot"): {"easy": 0.8, "medium": 0.6, "hard": 0.4},
    ("Hopper", "torso"): {"easy": 1.2, "medium": 1.6, "hard": 2.0},
    ("Walker2d", "torso"): {"easy": 1.2, "medium": 1.6, "hard": 2.0},
    ("Walker2d", "leg"): {"easy": 0.5, "medium": 0.35, "hard": 0.2},
    ("Ant", "alllegs"): {"easy": 0.8, "medium": 0.5, "hard": 0.2},
    ("Ant", "halflegs"): {"easy": 0.8, "medium": 0.5, "hard": 0.2},
}
MORPH_TORSO_RADIUS: Mapping[str, float] = {"easy": 1.5, "medium": 2.0, "hard": 2.5}


class UnknownTaskError(KeyError, ValueError):
    """An id that names no task. A KeyError *and* a ValueError, so either ``except`` works."""

    def __str__(self) -> str:  # KeyError would quote the whole message
        return str(self.args[0]) if self.args else ""


def _check_factor(name: str, value: float) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a positive finite number, got {value!r}") from None
    if not math.isfinite(v) or v <= 0.0:
        raise ValueError(
            f"{name} must be a positive finite number (1.0 = unchanged), got {value!r}"
        )
    if not FACTOR_RANGE[0] <= v <= FACTOR_RANGE[1]:
        # far outside ODRL's 0.1-5.0; beyond this the edited XML's numbers stop being physical
        raise ValueError(f"{name} {v:g} is outside [{FACTOR_RANGE[0]:g}, {FACTOR_RANGE[1]:g}] (ODRL uses 0.1 to 5.0)")
    return v


FACTOR_RANGE = (1e-3, 1e3)


@dataclass(frozen=True)
class Shift:
    """What a target world changes relative to its robot's source world.

    Attributes:
        gravity: factor on the gravity vector (1.0 or None = unchanged).
        friction: factor on every friction value written in the robot's XML (default class
            and geoms). This is ODRL's rule; on Hopper it leaves the floor unscaled.
        kinematic: (part, factor) pairs: the joint ranges of that part shrink toward the point of
            the range nearest 0, ``new = a + factor * (old - a)``.
        morph: (part, level) pairs, level in easy/medium/hard.
    """

    gravity: float | None = None
    friction: float | None = None
    kinematic: tuple[tuple[str, float], ...] = ()
    morph: tuple[tuple[str, str], ...] = ()

    def validate(self, robot: str) -> Shift:
        """Raise ValueError naming the valid values if this shift does not fit `robot`."""
        robot = check_robot(robot)
        if self.gravity is not None:
            _check_factor("gravity factor", self.gravity)
        if self.friction is not None:
            _check_factor("friction factor", self.friction)
        parts = KINEMATIC_JOINTS[robot]
        seen: set[str] = set()
        for part, factor in self.kinematic:
            if part not in parts:
                raise ValueError(
                    f"kinematic part {part!r} does not exist for {robot}; valid parts: "
                    f"{', '.join(parts)}"
                )
            if part in seen:
                raise ValueError(f"kinematic part {part!r} is given twice")
            seen.add(part)
            _check_factor(f"kinematic factor of {part!r}", factor)
        mparts = MORPH_PARTS[robot]
        mseen: set[str] = set()
        for part, level in self.morph:
            if part not in mparts:
                raise ValueError(
                    f"morph part {part!r} does not exist for {robot}; valid parts: {', '.join(mparts)}"
                )
            if level not in LEVELS:
                raise ValueError(
                    f"morph level {level!r} of {part!r} is not valid; valid levels: {', '.join(LEVELS)}"
                )
            if part in mseen:
                raise ValueError(f"morph part {part!r} is given twice")
            mseen.add(part)
        if robot == "Ant" and {"alllegs", "halflegs"} <= mseen:
            raise ValueError("Ant morph parts 'alllegs' and 'halflegs' overlap; give only one")
        return self

    @property
    def is_identity(self) -> bool:
        return (
            self.gravity in (None, 1.0)
            and self.friction in (None, 1.0)
            and not self.kinematic
            and not self.morph
        )


def check_robot(robot: str) -> str:
    """The canonical robot name for `robot` (case-insensitive); ValueError otherwise."""
    for r in ROBOTS:
        if isinstance(robot, str) and robot.lower() in (r.lower(), r.lower().replace("2d", "")):
            return r
    raise ValueError(f"robot {robot!r} is not one of {', '.join(ROBOTS)}")


def make_shift(
    robot: str,
    *,
    gravity: float | None = None,
    friction: float | None = None,
    kinematic: Mapping[str, float | str] | Iterable[tuple[str, float | str]] | None = None,
    morph: Mapping[str, str] | Iterable[tuple[str, str]] | None = None,
) -> Shift:
    """Build and validate a :class:`Shift` from keyword form.

    Kinematic values may be a level name (easy/medium/hard) or a positive factor.
    Example: ``make_shift("Walker2d", gravity=0.75, kinematic={"footjnt": "hard"})``.
    """
    robot = check_robot(robot)
    kin_items = kinematic.items() if isinstance(kinematic, Mapping) else (kinematic or ())
    kin = []
    for part, value in kin_items:
        if isinstance(value, str):
            if value not in KINEMATIC_FACTORS:
                raise ValueError(
                    f"kinematic level {value!r} of {part!r} is not valid; valid levels: "
                    f"{', '.join(LEVELS)} (or a positive factor)"
                )
            value = KINEMATIC_FACTORS[value]
        kin.append((part, _check_factor(f"kinematic factor of {part!r}", value)))
    morph_items = morph.items() if isinstance(morph, Mapping) else (morph or ())
    shift = Shift(
        gravity=None if gravity is None else _check_factor("gravity factor", gravity),
        friction=None if friction is None else _check_factor("friction factor", friction),
        kinematic=tuple(kin),
        morph=tuple((str(p), str(lv)) for p, lv in morph_items),
    )
    return shift.validate(robot)


@dataclass(frozen=True)
class TaskSpec:
    """One catalogued task.

    Attributes:
        id: canonical id, e.g. ``HalfCheetah-gravity-0.5``.
        robot: HalfCheetah, Hopper, Walker2d or Ant.
        kind: source, gravity, friction, kinematic or morph.
        part: kinematic joint group or morph body part (None for the others).
        level: ``0.1``/``0.5``/``2.0``/``5.0`` or ``easy``/``medium``/``hard`` (None for source).
        factor: the number behind the level where one exists (gravity/friction k, kinematic
            shrink factor, morph factor per MORPH_FACTORS), else None.
        odrl_id: ODRL's spelling (also its reference-score key).
        shift: the declarative change.
    """

    id: str
    robot: str
    kind: str
    part: str | None
    level: str | None
    factor: float | None
    odrl_id: str
    shift: Shift = field(repr=False)

    def metadata(self) -> dict:
        """Plain-JSON metadata (no shift object)."""
        return {
            "id": self.id,
            "robot": self.robot,
            "kind": self.kind,
            "part": self.part,
            "level": self.level,
            "factor": self.factor,
            "odrl_id": self.odrl_id,
        }


def _build_catalogue() -> dict[str, TaskSpec]:
    cat: dict[str, TaskSpec] = {}

    def add(robot, kind, part, level, factor, shift):
        tid = "-".join(x for x in (robot, kind, part, level) if x is not None)
        cat[tid] = TaskSpec(tid, robot, kind, part, level, factor, tid.lower(), shift.validate(robot))

    for robot in ROBOTS:
        add(robot, "source", None, None, None, Shift())
        for kind in ("gravity", "friction"):
            for level in FACTOR_LEVELS:
                add(robot, kind, None, level, float(level), Shift(**{kind: float(level)}))
        for part in KINEMATIC_JOINTS[robot]:
            for level in LEVELS:
                f = KINEMATIC_FACTORS[level]
                add(robot, "kinematic", part, level, f, Shift(kinematic=((part, f),)))
        for part in MORPH_PARTS[robot]:
            for level in LEVELS:
                f = MORPH_FACTORS.get((robot, part), {}).get(level)
                add(robot, "morph", part, level, f, Shift(morph=((part, level),)))
    return cat


@lru_cache(maxsize=1)
def catalogue() -> Mapping[str, TaskSpec]:
    """Canonical id -> TaskSpec for all 84 tasks (80 targets + 4 sources), in a fixed order."""
    return types.MappingProxyType(_build_catalogue())


def list_tasks(robot: str | None = None, kind: str | None = None) -> list[TaskSpec]:
    """The catalogued tasks, optionally only those of `robot` and/or shift `kind`."""
    if robot is not None:
        robot = check_robot(robot)
    if kind is not None and kind not in KINDS:
        raise ValueError(f"kind {kind!r} is not one of {', '.join(KINDS)}")
    return [
        t
        for t in catalogue().values()
        if (robot is None or t.robot == robot) and (kind is None or t.kind == kind)
    ]


def task_ids(include_sources: bool = True) -> list[str]:
    """All canonical ids (sources first within each robot)."""
    return [t.id for t in catalogue().values() if include_sources or t.kind != "source"]


@lru_cache(maxsize=1)
def _by_lower() -> dict[str, str]:
    return {tid.lower(): tid for tid in catalogue()}


def close_matches(task: str, n: int = 5) -> list[str]:
    """Up to `n` canonical ids that look like `task`."""
    lower = _by_lower()
    hits = difflib.get_close_matches(str(task).lower(), list(lower), n=n, cutoff=0.5)
    return [lower[h] for h in hits]


def valid_levels(task: str) -> tuple[str, list[str]] | None:
    """For an id whose level is wrong (``HalfCheetah-gravity-0.7``): (its prefix, valid levels)."""
    low = task.lower()
    prefixes: dict[str, list[str]] = {}
    for t in catalogue().values():
        if t.level is not None:
            prefixes.setdefault(t.id[: -len(t.level) - 1], []).append(t.level)
    for prefix, levels in prefixes.items():
        if low.startswith(prefix.lower() + "-"):
            return prefix, levels
    return None


def resolve_task_id(task: str) -> str:
    """Map a canonical id or ODRL's spelling (any case) to the canonical id.

    A leading ``odrl_envs:`` (gymnasium's module prefix) is accepted.

    Raises:
        UnknownTaskError (a KeyError and a ValueError): `task` names no task; the message lists
            the closest valid ids.
    """
    if not isinstance(task, str):
        raise UnknownTaskError(f"task id must be a string, got {type(task).__name__}: {task!r}")
    key = task.strip()
    if key.startswith("odrl_envs:"):
        key = key[len("odrl_envs:"):]
    try:
        return _by_lower()[key.lower()]
    except KeyError:
        pass
    hint = close_matches(key)
    msg = f"unknown task {task!r}"
    levels = valid_levels(key)
    if levels:
        msg += f"; valid levels for {levels[0]}: {', '.join(levels[1])}"
    msg += f"; closest valid ids: {', '.join(hint)}" if hint else ""
    msg += " (all ids: odrl_envs.task_ids())"
    raise UnknownTaskError(msg)


def robot_of(task: str) -> str:
    """The robot of a task id (canonical or ODRL spelling) or of a robot name:
    'HalfCheetah-gravity-0.5' -> 'HalfCheetah'. ValueError, with close matches, for an unknown id."""
    if task in ROBOTS:
        return task
    return resolve_task_id(task).split("-")[0]


def get_task(task: str) -> TaskSpec:
    """The TaskSpec of a canonical id or ODRL spelling (see :func:`resolve_task_id`)."""
    return catalogue()[resolve_task_id(task)]


class _CallableModule(types.ModuleType):
    """Lets ``odrl_envs.tasks(...)`` list tasks while ``odrl_envs.tasks.X`` stays this module."""

    def __call__(self, robot: str | None = None, kind: str | None = None) -> list[TaskSpec]:
        return list_tasks(robot=robot, kind=kind)


sys.modules[__name__].__class__ = _CallableModule
