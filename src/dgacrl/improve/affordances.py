"""What the scenes afford: the vocabulary of autonomous robot adaptation (paper, Sec. "Autonomous Robot
Adaptation"), read by ``improve/proposer.py``.

- scene objects read from the observation's object tokens (``SceneObject``, ``scene_objects``);
- what a proposer returns (``Proposal`` with its ``ContactTarget`` and, in suite scenes, an
  ``InteractionCriterion``) and the pluggable ``InstructionProposer`` protocol;
- the affordance tables: ``AFFORDANCES`` (the Box scene: each interaction a registered task) and
  ``SCENE_AFFORDANCES`` / ``SCENE_INTERACTIONS`` (every other scene of the suite), default proposal weights,
  the contact geometry (``ContactGeometry``, the experts' numbers) and the instruction strings.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import mujoco
import numpy as np

from dgacrl import keys
from dgacrl.envs.props import CATEGORIES, NUM_CATEGORIES
from dgacrl.world_state import TOKEN_ARTICULATION, is_effector
from dgacrl.envs.tasks.interactions import (
    DIRECTION_PHRASES,
    DIRECTIONS,
    INTERACTIONS,
    PARAMETERS,
)
from dgacrl.envs.tasks.socks import SocksConfig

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
ARTICULATION = TOKEN_ARTICULATION  # index of the articulation state in an object token
#: the drawer's geometry (the Socks drawer, the suite's only one): its pull tab is not a token of its own
_DRAWER = SocksConfig()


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
    """The real (unmasked) object tokens of ``obs`` as ``SceneObject``s, in token order (no effector)."""
    tokens = np.asarray(obs[keys.TOKENS], dtype=np.float64)
    mask = np.asarray(obs[keys.TOKEN_MASK], dtype=bool) & ~is_effector(tokens)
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
    Press: the closed hand ``press_standoff`` above the part's top. Pull, sliding part (a drawer): the open
    hand at the centre of its pull tab (``drawer_tab``), fingers opening across the pull so they straddle
    the tab's thickness, as the ``open_drawer`` expert pinches it. Pull, hinged part: the open hand
    ``pull_depth`` below the top of its pull tab (a ``handle`` within ``handle_radius`` of its free edge;
    without one, of the free edge), fingers opening along the pull so they straddle it.
    """

    standoff: float = 0.04  # m between the object's face and the grasp point
    cube_push_lift: float = 0.006  # m above the cube centre (a Panda's fingertips reach 2.3 cm below it)
    push_closure: Mapping[str, float] = field(default_factory=lambda: {"cube": 1.0, "box": 0.0})
    max_grasp_half: float = 0.04  # m; the open fingers span ~8 cm
    press_standoff: float = 0.01  # m above a button's top
    pull_depth: float = 0.02  # m below the top of a hinged part's pull tab (or of its free edge)
    handle_radius: float = 0.05  # m between a hinged part's free edge and its pull tab
    move_distance: float = 0.10  # m a "move" carries the object (its end must be in the workspace)
    blocker_margin: float = 0.01  # m a covering object's footprint is grown by
    #: a drawer's pull tab (``SocksConfig``): a fin on the middle of the front panel, its top flush with the
    #: panel's, sticking ``tab_length`` (m) out of it, ``tab_height`` (m) tall
    tab_length: float = _DRAWER.tab_length
    tab_height: float = _DRAWER.tab_height

    def drawer_tab(self, obj: SceneObject, d_xy: np.ndarray) -> np.ndarray:
        """[3] centre of the pull tab of drawer ``obj`` pulled out along the unit xy ``d_xy``, from its token
        alone: on the face that leads the pull, centred across it, half the tab's length out of the face
        and half its height below the panel's top (``SocksConfig.tab_center``: the token's half extent
        along the pull is ``-face_offset``, its height ``drawer_face_height``)."""
        xy = obj.centre[:2] + d_xy * (obj.support(d_xy) + self.tab_length / 2)
        return np.array([*xy, obj.top - self.tab_height / 2])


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
