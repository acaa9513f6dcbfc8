"""Instruction proposers for autonomous robot adaptation (paper, Sec. "Autonomous Robot Adaptation").

A proposer looks at a scene and proposes one plausible atomic interaction: the task env to run, its
instruction string (exactly the string of the human-video corpus, so the pretrained policy knows it) and
the contact target the pre-contact motion should reach. In the paper a VLM proposes the instruction and
VidBot's affordance model finds the contact region; ``AffordanceProposer`` stands in for both with
affordance tables over object categories and contact geometry derived from the object pose and, for
articulated parts, the joint (docs/adaptation.md):

- the Box scene (Box and its atomic interactions, ``envs/tasks/interactions.py``): ``AFFORDANCES``, each
  interaction a registered task with its own success criterion;
- every other scene of the task suite: ``SCENE_AFFORDANCES`` (graspable objects: pick, move; drawer and
  door: open by pulling, close by pushing along the joint; a raised lid: close; a button: press), run in
  the scene's own task env with a success criterion read from the object's token
  (``InteractionCriterion``), plus the scene's own task instruction from an afforded contact ("task").

Any object with ``propose(env, obs, rng) -> Proposal`` plugs in (``InstructionProposer``).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import NamedTuple, Protocol, runtime_checkable

import mujoco
import numpy as np

from dgacrl import keys
from dgacrl.envs.props import CATEGORIES, NUM_CATEGORIES
from dgacrl.envs.tasks.interactions import (
    DIRECTION_PHRASES,
    DIRECTIONS,
    INTERACTIONS,
    PARAMETERS,
)
from dgacrl.experts.waypoints import grasp_yaw

#: categories whose body origin is at the bottom (a box's floor, a cabinet's base), not at the centre
#: (read off every suite scene: the token position of these sits on the table or a floor)
BOTTOM_ORIGIN = frozenset({"box", "brush", "dustpan", "drawer", "basket", "cooker", "stove", "sink", "microwave",
                           "sofa", "pan"})
#: categories that do not block a top-down approach to what lies in or on them (open containers, seats,
#: flat things); any other object covering a contact point from above makes it infeasible
OPEN_FROM_ABOVE = frozenset({"box", "basket", "drawer", "pan", "sink", "dustpan", "cooker", "sofa", "plate", "stain",
                             "stove"})
#: the scenes of the Box family (Box and its atomic interactions share one scene and its ``AFFORDANCES``)
BOX_SCENES = frozenset({"box", *INTERACTIONS})
#: index of the articulation state in an object token (``envs/observation.py``)
ARTICULATION = 12 + NUM_CATEGORIES


@dataclass(frozen=True)
class SceneObject:
    """One object read from the observation's object tokens (``envs/observation.py`` layout)."""

    index: int  # token index
    category: str
    position: np.ndarray  # [3] body origin, world frame (m)
    yaw: float  # rad about world z
    half_extent: np.ndarray  # [3] local half-extent (m)
    articulation: float = 0.0  # normalized joint position (or task state) in [0, 1]

    @property
    def centre(self) -> np.ndarray:
        """[3] geometric centre (the body origin lifted by the half height for bottom-origin props)."""
        lift = self.half_extent[2] if self.category in BOTTOM_ORIGIN else 0.0
        return self.position + np.array([0.0, 0.0, lift])

    @property
    def top(self) -> float:
        """Height (m) of the object's top."""
        return float(self.centre[2] + self.half_extent[2])

    def support(self, direction: np.ndarray) -> float:
        """Half-width (m) of the yawed footprint along the unit xy ``direction [2]``."""
        rel = float(np.arctan2(direction[1], direction[0])) - self.yaw
        return float(self.half_extent[0] * abs(np.cos(rel)) + self.half_extent[1] * abs(np.sin(rel)))

    def covers(self, xy: np.ndarray, margin: float = 0.0) -> bool:
        """Whether the xy point ``xy [2]`` lies in the yawed footprint, grown by ``margin`` (m)."""
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        dx, dy = np.asarray(xy, dtype=np.float64)[:2] - self.centre[:2]
        local = np.array([c * dx + s * dy, -s * dx + c * dy])
        return bool(np.all(np.abs(local) <= self.half_extent[:2] + margin))


def scene_objects(obs: Mapping) -> list[SceneObject]:
    """The real (unmasked) object tokens of ``obs`` as ``SceneObject``s, in token order."""
    tokens = np.asarray(obs[keys.TOKENS], dtype=np.float64)
    mask = np.asarray(obs[keys.TOKEN_MASK], dtype=bool)
    out = []
    for i in np.flatnonzero(mask):
        tok = tokens[i]
        category = CATEGORIES[int(np.argmax(tok[12:12 + NUM_CATEGORIES]))]
        out.append(SceneObject(int(i), category, tok[0:3].copy(), float(np.arctan2(tok[4], tok[3])),
                               tok[9:12].copy(), float(tok[ARTICULATION])))
    return out


@dataclass(frozen=True)
class ContactTarget:
    """Where the pre-contact motion ends: grasp-frame ``position [3]`` (world, m), top-down ``yaw`` (rad)
    and hand ``closure`` in [0, 1] at contact (0 open for a grasp, 1 closed for a cube push)."""

    position: np.ndarray
    yaw: float
    closure: float

    def to_dict(self) -> dict:
        return {"position": [float(x) for x in self.position], "yaw": float(self.yaw), "closure": float(self.closure)}


@dataclass(frozen=True)
class InteractionCriterion:
    """Success of an atomic interaction run in a suite scene's own env, read from the object tokens.

    ``pick``: the object's token rose ``threshold`` m above ``start``; ``move``: it moved ``threshold`` m
    along ``direction`` (and no more across it than along it); ``open`` / ``press``: its articulation
    reached ``threshold`` (>=); ``close``: it fell to ``threshold`` (<=). The episode ends on success or
    after ``max_steps`` control steps (pre-contact included), like the Box interactions' time limits.
    """

    interaction: str
    object_index: int
    start: tuple[float, float, float]  # the object's token position at the start (m)
    threshold: float
    max_steps: int
    parameters: dict = field(default_factory=dict)  # e.g. {"direction": "left"} (move)

    def success(self, obs: Mapping) -> bool:
        tok = np.asarray(obs[keys.TOKENS][self.object_index], dtype=np.float64)
        if self.interaction == "pick":
            return bool(tok[2] - self.start[2] >= self.threshold)
        if self.interaction == "move":
            d = np.asarray(DIRECTIONS[self.parameters["direction"]], dtype=np.float64)
            delta = tok[:2] - np.asarray(self.start[:2])
            along, across = float(delta @ d), float(abs(delta[0] * d[1] - delta[1] * d[0]))
            return along >= self.threshold and across <= along
        if self.interaction == "close":
            return bool(tok[ARTICULATION] <= self.threshold)
        return bool(tok[ARTICULATION] >= self.threshold)

    def to_dict(self) -> dict:
        return {"interaction": self.interaction, "object_index": self.object_index,
                "start": [float(x) for x in self.start], "threshold": float(self.threshold),
                "max_steps": int(self.max_steps), "parameters": dict(self.parameters)}


@dataclass(frozen=True)
class Proposal:
    """One proposed interaction: run ``task`` (``envs.registry.TASKS``) with ``task_kwargs``, conditioned on
    ``instruction``, after reaching ``contact`` on object token ``object_index`` (``category``).

    ``interaction`` names what is proposed (the key of the proposer's weights: a Box interaction, a
    ``SCENE_INTERACTIONS`` entry or "task"); ``criterion`` replaces the task's success criterion and time
    limit for an atomic interaction in a suite scene (None: the task's own)."""

    task: str
    task_kwargs: dict
    instruction: str
    contact: ContactTarget
    object_index: int
    category: str
    kind: str  # "grasp" | "push" | "pull" | "press"
    interaction: str = ""
    criterion: InteractionCriterion | None = None

    def to_meta(self) -> dict:
        """JSON-able description (stored in the episode metadata)."""
        meta = {"task": self.task, "task_kwargs": dict(self.task_kwargs), "instruction": self.instruction,
                "contact": self.contact.to_dict(), "object_index": self.object_index, "category": self.category,
                "kind": self.kind}
        if self.interaction and self.interaction != self.task:
            meta["interaction"] = self.interaction
        if self.criterion is not None:
            meta["criterion"] = self.criterion.to_dict()
        return meta


@runtime_checkable
class InstructionProposer(Protocol):
    """Pluggable proposer: ``propose(env, obs, rng) -> Proposal`` for the scene of ``obs`` (``env`` is the
    environment showing it, e.g. for its workspace)."""

    def propose(self, env, obs: Mapping, rng: np.random.Generator) -> Proposal: ...


@dataclass(frozen=True)
class Affordance:
    """An interaction an object category affords: the ``task`` it runs (Box scene: a registered
    interaction task; other scenes: a ``SCENE_INTERACTIONS`` name), the contact ``kind`` and the other
    categories the scene must hold (``requires``, e.g. the box for "put the cube in the box")."""

    task: str
    kind: str  # "grasp" (at the object centre) | "push" (behind it) | "pull" (grip its face) | "press"
    requires: tuple[str, ...] = ()


#: category -> what it affords in the Box scene (cube: push in 4 directions, lift, move to 5 regions, put
#: in the box; box: push in 4 directions). Instruction parameters come from ``interactions.PARAMETERS``.
AFFORDANCES: dict[str, tuple[Affordance, ...]] = {
    "cube": (Affordance("push", "push"), Affordance("lift", "grasp"), Affordance("move", "grasp"),
             Affordance("box", "grasp", requires=("box",))),
    "box": (Affordance("push_box", "push"),),
}


@dataclass(frozen=True)
class SceneInteraction:
    """An atomic interaction in a suite scene: its instruction ``phrase`` (``{object}`` = the category,
    ``{direction}`` the direction phrase of ``interactions.DIRECTION_PHRASES``), the success
    ``threshold`` and time limit of its ``InteractionCriterion``, its instruction ``parameter`` and the
    ``articulation`` window in which it is feasible (something left to open, close or press)."""

    phrase: str
    threshold: float
    max_steps: int = 80
    parameter: str | None = None
    articulation: tuple[float, float] = (0.0, 1.0)


#: the atomic interactions of suite scenes (thresholds: m lifted / moved, or normalized articulation)
SCENE_INTERACTIONS: dict[str, SceneInteraction] = {
    "pick": SceneInteraction("pick up the {object}", 0.05),
    "move": SceneInteraction("move the {object} {direction}", 0.06, max_steps=120, parameter="direction"),
    "open": SceneInteraction("open the {object}", 0.6, articulation=(0.0, 0.5)),
    "close": SceneInteraction("close the {object}", 0.05, articulation=(0.2, 1.0)),
    "press": SceneInteraction("press the {object}", 0.6, articulation=(0.0, 0.3)),
}
#: loose objects a hand can pick up top-down (the suite's free bodies that fit between the fingers)
GRASPABLE = ("cube", "cylinder", "sphere", "sock", "vegetable", "drink", "sponge", "ball", "brush")
#: category -> what it affords in every other scene; categories not listed (furniture, containers, the
#: stain, the microwave's pull tab, the plate) afford nothing and are skipped. A kitchen lid is latched
#: shut (its button opens it), so it only affords closing.
SCENE_AFFORDANCES: dict[str, tuple[Affordance, ...]] = {
    **{c: (Affordance("pick", "grasp"), Affordance("move", "grasp")) for c in GRASPABLE},
    "drawer": (Affordance("open", "pull"), Affordance("close", "push")),
    "door": (Affordance("open", "pull"), Affordance("close", "push")),
    "lid": (Affordance("close", "push"),),
    "button": (Affordance("press", "press"),),
}
#: the weight key of a proposal of the scene's own task instruction (from an afforded contact)
TASK_PROPOSAL = "task"
#: default proposal weights per interaction (normalized over the feasible ones; parameters uniform).
#: "move" is Box's move-to-a-region in the Box scene and the suite scenes' move-in-a-direction elsewhere.
DEFAULT_WEIGHTS: dict[str, float] = {"push": 0.25, "lift": 0.2, "move": 0.2, "push_box": 0.2, "box": 0.15,
                                     "pick": 0.25, "open": 0.2, "close": 0.2, "press": 0.2, TASK_PROPOSAL: 0.3}


@dataclass(frozen=True)
class ContactGeometry:
    """Contact regions relative to the object (the experts' numbers, so contacts match the human corpus).

    Grasp: grasp frame at the object centre, yaw aligned with a face (nearest to 0; across the short side
    of an elongated object), open hand; objects wider than ``max_grasp_half`` on both sides are not
    graspable. Push: ``standoff`` behind the face the push starts from (support of the yawed footprint
    along the push direction), fingers opening across the direction; the cube is pushed with the closed
    hand ``cube_push_lift`` above its centre, the box with the open hand at its mid-height, articulated
    parts with the closed hand (a drawer at its front panel's mid-height, a hinged part at its free edge).
    Press: the closed hand ``press_standoff`` above the part's top. Pull: the open hand
    ``pull_depth`` below the top edge of the face (or the pull tab, a ``handle`` within ``handle_radius``
    of a hinged part's free edge), fingers opening along the pull so they straddle it.
    """

    standoff: float = 0.04  # m between the object's face and the grasp point
    cube_push_lift: float = 0.006  # m above the cube centre (a Panda's fingertips reach 2.3 cm below it)
    push_closure: Mapping[str, float] = field(default_factory=lambda: {"cube": 1.0, "box": 0.0})
    max_grasp_half: float = 0.04  # m; the open fingers span ~8 cm
    press_standoff: float = 0.01  # m above a button's top
    pull_depth: float = 0.02  # m below the top edge of the gripped face
    handle_radius: float = 0.05  # m between a hinged part's free edge and its pull tab
    move_distance: float = 0.10  # m a "move" carries the object (its end must be in the workspace)
    blocker_margin: float = 0.01  # m a covering object's footprint is grown by


def instruction_of(task: str, task_kwargs: Mapping | None = None) -> str:
    """The instruction string of ``task`` with ``task_kwargs`` (as the human corpus writes it)."""
    from dgacrl.envs.registry import TASKS

    return TASKS[task][0](**dict(task_kwargs or {})).instruction


def task_choices(task: str) -> list[dict]:
    """Every instruction parameter setting of ``task``: ``[{"direction": "left"}, ...]`` or ``[{}]``."""
    param = PARAMETERS.get(task)
    return [{param[0]: v} for v in param[1]] if param else [{}]


def scene_choices(interaction: str) -> list[dict]:
    """Every parameter setting of a ``SCENE_INTERACTIONS`` entry: ``[{"direction": "left"}, ...]`` or ``[{}]``."""
    param = SCENE_INTERACTIONS[interaction].parameter
    return [{param: v} for v in DIRECTIONS] if param == "direction" else [{}]


def scene_instruction(interaction: str, category: str, kwargs: Mapping | None = None) -> str:
    """The instruction of a suite-scene interaction, e.g. ``("move", "sock", {"direction": "left"})`` ->
    "move the sock to the left"."""
    kw = dict(kwargs or {})
    phrases = {"direction": DIRECTION_PHRASES[kw["direction"]]} if "direction" in kw else {}
    return SCENE_INTERACTIONS[interaction].phrase.format(object=category, **phrases)


def interaction_instructions(tasks=("push", "lift", "move", "push_box", "box")) -> list[str]:
    """Every instruction string of ``tasks`` over all their parameters (e.g. a bundle-free vocabulary)."""
    return [instruction_of(t, kw) for t in tasks for kw in task_choices(t)]


def scene_of(env) -> str:
    """The scene (task name) ``env`` shows; ``"box"`` without an env."""
    return "box" if env is None else env.unwrapped.task.name


def joint_frame(env, index: int) -> tuple[str, np.ndarray, np.ndarray] | None:
    """``(kind, axis [3], anchor [3])`` of the articulation joint behind object token ``index`` in ``env``'s
    current state (None without one): ``kind`` "slide" (``axis``: the unit direction in which the
    articulation grows) or "hinge" (``axis``: the unit rotation axis about which it grows, right hand)."""
    base = env.unwrapped
    prop = base.task.props[index]
    if prop.joint is None:
        return None
    j = base.model.joint(prop.joint).id
    kind = {int(mujoco.mjtJoint.mjJNT_SLIDE): "slide", int(mujoco.mjtJoint.mjJNT_HINGE): "hinge"}.get(
        int(base.model.jnt_type[j]))
    if kind is None:
        return None
    sign = 1.0 if prop.joint_range[1] >= prop.joint_range[0] else -1.0
    return kind, sign * np.array(base.data.xaxis[j], dtype=np.float64), np.array(base.data.xanchor[j], dtype=np.float64)


class Candidate(NamedTuple):
    """One feasible proposal: ``obj`` and its ``aff``ordance with instruction parameters ``kwargs``, the
    ``contact``, the ``instruction``, the env ``task`` (with ``task_kwargs``) to run and the success
    ``criterion`` (None: the task's own)."""

    obj: SceneObject
    aff: Affordance
    kwargs: dict
    contact: ContactTarget
    instruction: str
    task: str
    task_kwargs: dict
    criterion: InteractionCriterion | None = None


class AffordanceProposer:
    """Stands in for the VLM + affordance model (docs/adaptation.md).

    Reads the objects present from the observation's tokens and their categories, lists what they afford
    (``affordances`` in the Box scene, ``scene_affordances`` in the other scenes of the suite), keeps the
    instructions that are feasible in this scene and draws a task by ``weights`` among the feasible ones
    and its parameter uniformly, with the contact target derived from the object's pose (and joint)
    (``ContactGeometry``). Feasible, Box scene: the interaction's own free-space constraint (``layout_ok``
    on the cube and box positions: nothing in the way of a push, a free target region) and a contact
    inside the embodiment's workspace. Other scenes: the contact (and a move's end) inside the workspace,
    nothing but open containers over the contact (the top-down approach is free), the object small
    enough to grasp, the articulation leaving something to do; each afforded contact also proposes the
    scene's own task instruction (weight "task"), which a human corpus of the suite holds. With
    ``vocabulary`` (e.g. the pretrained policy's instruction vocabulary) only instructions in it are
    proposed — the policy must understand what it is asked. Articulated parts need ``env`` (the joint).
    """

    def __init__(self, weights: Mapping[str, float] | None = None,
                 affordances: Mapping[str, tuple[Affordance, ...]] = AFFORDANCES,
                 geometry: ContactGeometry = ContactGeometry(), vocabulary=None,
                 scene_affordances: Mapping[str, tuple[Affordance, ...]] = SCENE_AFFORDANCES):
        from dgacrl.envs.registry import TASKS

        self.weights = dict(DEFAULT_WEIGHTS if weights is None else weights)
        box_known = {a.task for affs in affordances.values() for a in affs}
        scene_known = {a.task for affs in scene_affordances.values() for a in affs}
        known = box_known | scene_known | {TASK_PROPOSAL}
        unknown = sorted(set(self.weights) - known)
        if unknown:
            raise ValueError(f"weights name task(s) {unknown} that no affordance runs; choose from {sorted(known)}.")
        if any(w < 0 for w in self.weights.values()) or sum(self.weights.values()) <= 0:
            raise ValueError(f"weights must be >= 0 with a positive sum, got {self.weights}.")
        missing = sorted(box_known - set(TASKS))
        if missing:
            raise ValueError(f"affordances run unknown task(s) {missing}; register them in envs.registry.TASKS.")
        bad = sorted(scene_known - set(SCENE_INTERACTIONS))
        if bad:
            raise ValueError(f"scene_affordances run unknown interaction(s) {bad}; choose from "
                             f"{sorted(SCENE_INTERACTIONS)}.")
        self.affordances, self.geometry = dict(affordances), geometry
        self.scene_affordances = dict(scene_affordances)
        self.vocabulary = None if vocabulary is None else set(vocabulary)
        self._tasks: dict[tuple, object] = {}

    def _task(self, task: str, kwargs: dict):
        from dgacrl.envs.registry import TASKS

        key = (task, tuple(sorted(kwargs.items())))
        if key not in self._tasks:
            self._tasks[key] = TASKS[task][0](**kwargs)
        return self._tasks[key]

    def _known(self, instruction: str) -> bool:
        return self.vocabulary is None or instruction in self.vocabulary

    def candidates(self, env, obs: Mapping) -> list[Candidate]:
        """Every feasible proposal in the scene of ``obs`` (shown by ``env``; None: the Box scene)."""
        scene = scene_of(env)
        if scene in BOX_SCENES:
            return self._box_candidates(env, obs)
        return self._scene_candidates(env, obs, scene)

    # --- the Box scene --------------------------------------------------------------------------
    def _box_candidates(self, env, obs: Mapping) -> list[Candidate]:
        objects = scene_objects(obs)
        present = {o.category for o in objects}
        first = {}
        for o in objects:
            first.setdefault(o.category, o)
        out = []
        for obj in objects:
            for aff in self.affordances.get(obj.category, ()):
                if self.weights.get(aff.task, 0.0) <= 0 or not set(aff.requires) <= present:
                    continue
                for kwargs in task_choices(aff.task):
                    instruction = instruction_of(aff.task, kwargs)
                    if not self._known(instruction):
                        continue
                    if self._feasible(env, obj, aff, kwargs, first):
                        out.append(Candidate(obj, aff, kwargs, self.contact(obj, aff, kwargs), instruction, aff.task,
                                             kwargs))
        return out

    def _feasible(self, env, obj: SceneObject, aff: Affordance, kwargs: dict, first: dict) -> bool:
        task = self._task(aff.task, kwargs)
        if (hasattr(task, "layout_ok") and "cube" in first and "box" in first
                and not task.layout_ok(first["cube"].position[:2], first["box"].position[:2])):
            return False
        if env is not None:
            pos = self.contact(obj, aff, kwargs).position
            if not _in_workspace(env, pos):
                return False
        return True

    def contact(self, obj: SceneObject, aff: Affordance, kwargs: dict) -> ContactTarget:
        """The contact target of a Box-scene ``aff`` on ``obj`` (see ``ContactGeometry``)."""
        g = self.geometry
        if aff.kind == "grasp":
            return ContactTarget(obj.centre.copy(), grasp_yaw(obj.yaw), 0.0)
        if aff.kind == "push":
            d = np.asarray(DIRECTIONS[kwargs["direction"]], dtype=np.float64)
            pos = obj.centre.copy()
            pos[:2] -= d * (obj.support(d) + g.standoff)
            if obj.category == "cube":
                pos[2] += g.cube_push_lift
            yaw = grasp_yaw(float(np.arctan2(d[1], d[0])), symmetry=np.pi)  # fingers open across d
            return ContactTarget(pos, yaw, float(g.push_closure.get(obj.category, 0.0)))
        raise ValueError(f"Unknown affordance kind {aff.kind!r}; use 'grasp' or 'push'.")

    # --- the other scenes of the suite ----------------------------------------------------------
    def _scene_candidates(self, env, obs: Mapping, scene: str) -> list[Candidate]:
        objects = scene_objects(obs)
        present = {o.category for o in objects}
        out, contacts, seen = [], [], set()
        for obj in objects:
            for aff in self.scene_affordances.get(obj.category, ()):
                if not set(aff.requires) <= present:
                    continue
                spec = SCENE_INTERACTIONS[aff.task]
                lo, hi = spec.articulation
                got = self.scene_contact(env, objects, obj, aff) if lo <= obj.articulation <= hi else None
                if got is None:
                    continue
                if env is not None:  # a low contact (a 2 cm cube) at the workspace floor: fingertips reach below
                    floor = float(env.unwrapped.embodiment.workspace.low[2]) + 1e-3
                    pos = got[0].position.copy()
                    pos[2] = max(pos[2], floor)
                    got = (replace(got[0], position=pos), got[1])
                for kwargs in scene_choices(aff.task):
                    if not self._scene_feasible(env, objects, obj, kwargs, *got):
                        continue
                    contact = got[0]
                    if (obj.index, aff.kind) not in seen:
                        seen.add((obj.index, aff.kind))
                        contacts.append((obj, aff, contact))
                    instruction = scene_instruction(aff.task, obj.category, kwargs)
                    if self.weights.get(aff.task, 0.0) <= 0 or not self._known(instruction):
                        continue
                    criterion = InteractionCriterion(aff.task, obj.index, tuple(float(x) for x in obj.position),
                                                     spec.threshold, spec.max_steps, dict(kwargs))
                    out.append(Candidate(obj, aff, dict(kwargs), contact, instruction, scene, {}, criterion))
        instruction = env.unwrapped.task.instruction
        if self.weights.get(TASK_PROPOSAL, 0.0) > 0 and self._known(instruction):
            out += [Candidate(obj, Affordance(TASK_PROPOSAL, aff.kind), {}, contact, instruction, scene, {})
                    for obj, aff, contact in contacts]
        return out

    def scene_contact(self, env, objects: list[SceneObject], obj: SceneObject, aff: Affordance
                      ) -> tuple[ContactTarget, tuple[int, ...]] | None:
        """The contact target of a suite-scene ``aff`` on ``obj`` and the tokens it touches (the object and
        a pull tab), or None where the object cannot be handled that way (too wide, no joint)."""
        g = self.geometry
        if aff.kind == "grasp":
            hx, hy = (float(v) for v in obj.half_extent[:2])
            if min(hx, hy) > g.max_grasp_half:
                return None
            # fingers (opening along yaw + 90 deg) across the short side; a square/round object at any face
            yaw = grasp_yaw(obj.yaw + (np.pi / 2 if hy > hx + 1e-6 else 0.0),
                            np.pi if abs(hx - hy) > 1e-6 else np.pi / 2)
            return ContactTarget(obj.centre.copy(), yaw, 0.0), (obj.index,)
        frame = joint_frame(env, obj.index) if env is not None else None
        if frame is None:
            return None
        kind, axis, anchor = frame
        grow = aff.task in ("open", "press")  # the articulation grows along +axis
        if kind == "slide":
            d = axis if grow else -axis  # the part's motion asked for
            touched = (obj.index,)
            if aff.kind == "pull":  # grip the face that leads the motion at its top edge
                d_xy = _unit(d[:2])
                face = obj.centre[:2] + d_xy * obj.support(d_xy)
                return (ContactTarget(np.array([*face, obj.top - g.pull_depth]), _along_yaw(d_xy), 0.0), touched)
            standoff = g.press_standoff if aff.kind == "press" else g.standoff
            pos = obj.centre - d * (_support3(obj, d) + standoff)
            return ContactTarget(pos, _across_yaw(d, obj.yaw), 1.0), touched
        # hinge: the free edge (the far side of the part from the axis) moves along t as it opens
        r = obj.centre - anchor
        r_perp = r - (r @ axis) * axis
        edge = anchor + (r @ axis) * axis + 2.0 * r_perp
        t = np.cross(axis, r_perp)
        if np.linalg.norm(t) < 1e-9:
            return None
        t /= np.linalg.norm(t)
        d = t if grow else -t
        if aff.kind == "pull":
            handles = [o for o in objects if o.category == "handle"
                       and np.linalg.norm(o.centre[:2] - edge[:2]) <= g.handle_radius]
            grip = min(handles, key=lambda o: np.linalg.norm(o.centre[:2] - edge[:2]), default=None)
            xy, top = (grip.centre[:2], grip.top) if grip is not None else (edge[:2], float(edge[2] + obj.half_extent[2]))
            touched = (obj.index,) + ((grip.index,) if grip is not None else ())
            return ContactTarget(np.array([*xy, top - g.pull_depth]), _along_yaw(_unit(d[:2])), 0.0), touched
        return ContactTarget(edge - d * g.standoff, _across_yaw(d, obj.yaw), 1.0), (obj.index,)

    def _scene_feasible(self, env, objects: list[SceneObject], obj: SceneObject, kwargs: dict,
                        contact: ContactTarget, touched: tuple[int, ...]) -> bool:
        g = self.geometry
        pos = contact.position
        if env is not None and not _in_workspace(env, pos):
            return False
        if "direction" in kwargs and env is not None:  # a move's end must be reachable too
            end = obj.centre.copy()
            end[:2] += np.asarray(DIRECTIONS[kwargs["direction"]]) * g.move_distance
            if not _in_workspace(env, end):
                return False
        for o in objects:  # the top-down approach: nothing solid above the contact
            if (o.index not in touched and o.category not in OPEN_FROM_ABOVE and o.top > pos[2]
                    and o.covers(pos[:2], g.blocker_margin)):
                return False
        return True

    def propose(self, env, obs: Mapping, rng: np.random.Generator) -> Proposal:
        cands = self.candidates(env, obs)
        if not cands:
            present = sorted({o.category for o in scene_objects(obs)})
            vocab = "" if self.vocabulary is None else f", restricted to a vocabulary of {len(self.vocabulary)}"
            raise NoProposalError(f"No feasible interaction in this scene ({scene_of(env)}; objects: {present}, "
                                  f"weights: {self.weights}{vocab}).")
        tasks = sorted({c.aff.task for c in cands})
        w = np.array([self.weights[t] for t in tasks], dtype=np.float64)
        task = tasks[int(rng.choice(len(tasks), p=w / w.sum()))]
        options = [c for c in cands if c.aff.task == task]
        c = options[int(rng.integers(len(options)))]
        return Proposal(task=c.task, task_kwargs=dict(c.task_kwargs), instruction=c.instruction, contact=c.contact,
                        object_index=c.obj.index, category=c.obj.category, kind=c.aff.kind, interaction=task,
                        criterion=c.criterion)


class NoProposalError(RuntimeError):
    """The proposer found nothing feasible to do in a scene (the collector draws another scene)."""


def _in_workspace(env, pos: np.ndarray) -> bool:
    ws = env.unwrapped.embodiment.workspace
    return not (np.any(pos < np.asarray(ws.low)) or np.any(pos > np.asarray(ws.high)))


def _unit(v: np.ndarray) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return np.asarray(v, dtype=np.float64) / n if n > 1e-9 else np.zeros_like(v, dtype=np.float64)


def _support3(obj: SceneObject, d: np.ndarray) -> float:
    """Half-width (m) of the yawed box along the unit 3-D direction ``d``."""
    d_xy = np.asarray(d[:2], dtype=np.float64)
    n = float(np.linalg.norm(d_xy))
    horizontal = obj.support(d_xy / n) * n if n > 1e-9 else 0.0
    return float(horizontal + obj.half_extent[2] * abs(d[2]))


def _across_yaw(d: np.ndarray, fallback: float) -> float:
    """Top-down yaw with the fingers opening across the push direction ``d`` (a vertical push: the
    object's ``fallback`` yaw)."""
    if np.linalg.norm(d[:2]) < 0.3:
        return grasp_yaw(fallback)
    return grasp_yaw(float(np.arctan2(d[1], d[0])), symmetry=np.pi)


def _along_yaw(d_xy: np.ndarray) -> float:
    """Top-down yaw with the fingers opening along ``d_xy`` (straddling a panel or tab pulled along it)."""
    return grasp_yaw(float(np.arctan2(d_xy[1], d_xy[0])) + np.pi / 2, symmetry=np.pi)
