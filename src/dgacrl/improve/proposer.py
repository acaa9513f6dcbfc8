"""Instruction proposers for autonomous robot adaptation (paper, Sec. "Autonomous Robot Adaptation").

A proposer looks at a scene and proposes one plausible atomic interaction: the task to run (an atomic
interaction of ``envs/tasks/interactions.py`` or the full task), its instruction string (exactly the
string of the human-video corpus, so the pretrained policy knows it) and the contact target the
pre-contact motion should reach. In the paper a VLM proposes the instruction and VidBot's affordance
model finds the contact region; ``AffordanceProposer`` stands in for both with a small affordance table
over object categories and contact geometry derived from the object pose (docs/adaptation.md).

Any object with ``propose(env, obs, rng) -> Proposal`` plugs in (``InstructionProposer``).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from dgacrl import keys
from dgacrl.envs.props import CATEGORIES, NUM_CATEGORIES
from dgacrl.envs.tasks.interactions import DIRECTIONS, PARAMETERS
from dgacrl.experts.waypoints import grasp_yaw

#: categories whose body origin is at the bottom (the box's floor), not at the centre
BOTTOM_ORIGIN = frozenset({"box"})


@dataclass(frozen=True)
class SceneObject:
    """One object read from the observation's object tokens (``envs/observation.py`` layout)."""

    index: int  # token index
    category: str
    position: np.ndarray  # [3] body origin, world frame (m)
    yaw: float  # rad about world z
    half_extent: np.ndarray  # [3] local half-extent (m)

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


def scene_objects(obs: Mapping) -> list[SceneObject]:
    """The real (unmasked) object tokens of ``obs`` as ``SceneObject``s, in token order."""
    tokens = np.asarray(obs[keys.TOKENS], dtype=np.float64)
    mask = np.asarray(obs[keys.TOKEN_MASK], dtype=bool)
    out = []
    for i in np.flatnonzero(mask):
        tok = tokens[i]
        category = CATEGORIES[int(np.argmax(tok[12:12 + NUM_CATEGORIES]))]
        out.append(SceneObject(int(i), category, tok[0:3].copy(), float(np.arctan2(tok[4], tok[3])),
                               tok[9:12].copy()))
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
class Proposal:
    """One proposed interaction: run ``task`` (``envs.registry.TASKS``) with ``task_kwargs``, conditioned on
    ``instruction``, after reaching ``contact`` on object token ``object_index`` (``category``)."""

    task: str
    task_kwargs: dict
    instruction: str
    contact: ContactTarget
    object_index: int
    category: str
    kind: str  # "grasp" | "push"

    def to_meta(self) -> dict:
        """JSON-able description (stored in the episode metadata)."""
        return {"task": self.task, "task_kwargs": dict(self.task_kwargs), "instruction": self.instruction,
                "contact": self.contact.to_dict(), "object_index": self.object_index, "category": self.category,
                "kind": self.kind}


@runtime_checkable
class InstructionProposer(Protocol):
    """Pluggable proposer: ``propose(env, obs, rng) -> Proposal`` for the scene of ``obs`` (``env`` is the
    environment showing it, e.g. for its workspace)."""

    def propose(self, env, obs: Mapping, rng: np.random.Generator) -> Proposal: ...


@dataclass(frozen=True)
class Affordance:
    """An interaction an object category affords: the ``task`` it runs, the contact ``kind`` and the
    other categories the scene must hold (``requires``, e.g. the box for "put the cube in the box")."""

    task: str
    kind: str  # "grasp" (grasp frame at the object centre) | "push" (behind the object)
    requires: tuple[str, ...] = ()


#: category -> what it affords (cube: push in 4 directions, lift, move to 5 regions, put in the box;
#: box: push in 4 directions). Instruction parameters come from ``interactions.PARAMETERS``.
AFFORDANCES: dict[str, tuple[Affordance, ...]] = {
    "cube": (Affordance("push", "push"), Affordance("lift", "grasp"), Affordance("move", "grasp"),
             Affordance("box", "grasp", requires=("box",))),
    "box": (Affordance("push_box", "push"),),
}
#: default proposal weights per task (normalized over the feasible ones; parameters uniform)
DEFAULT_WEIGHTS: dict[str, float] = {"push": 0.25, "lift": 0.2, "move": 0.2, "push_box": 0.2, "box": 0.15}


@dataclass(frozen=True)
class ContactGeometry:
    """Contact regions relative to the object (the experts' numbers, so contacts match the human corpus).

    Grasp: grasp frame at the object centre, yaw aligned with a face (nearest to 0), open hand.
    Push: ``standoff`` behind the face the push starts from (support of the yawed footprint along the
    push direction), fingers opening across the direction; the cube is pushed with the closed hand
    ``cube_push_lift`` above its centre, the box with the open hand at its mid-height.
    """

    standoff: float = 0.04  # m between the object's face and the grasp point
    cube_push_lift: float = 0.006  # m above the cube centre (a Panda's fingertips reach 2.3 cm below it)
    push_closure: Mapping[str, float] = field(default_factory=lambda: {"cube": 1.0, "box": 0.0})


def instruction_of(task: str, task_kwargs: Mapping | None = None) -> str:
    """The instruction string of ``task`` with ``task_kwargs`` (as the human corpus writes it)."""
    from dgacrl.envs.registry import TASKS

    return TASKS[task][0](**dict(task_kwargs or {})).instruction


def task_choices(task: str) -> list[dict]:
    """Every instruction parameter setting of ``task``: ``[{"direction": "left"}, ...]`` or ``[{}]``."""
    param = PARAMETERS.get(task)
    return [{param[0]: v} for v in param[1]] if param else [{}]


def interaction_instructions(tasks=("push", "lift", "move", "push_box", "box")) -> list[str]:
    """Every instruction string of ``tasks`` over all their parameters (e.g. a bundle-free vocabulary)."""
    return [instruction_of(t, kw) for t in tasks for kw in task_choices(t)]


class AffordanceProposer:
    """Stands in for the VLM + affordance model (docs/adaptation.md).

    Reads the objects present from the observation's tokens and their categories, lists what they afford
    (``affordances``), keeps the instructions that are feasible in this scene — the interaction's own
    free-space constraint (``layout_ok`` on the cube and box positions: nothing in the way of a push, a
    free target region) and a contact inside the embodiment's workspace — draws a task by ``weights``
    among the feasible ones and its parameter uniformly, and derives the contact target from the
    object's pose (``ContactGeometry``). With ``vocabulary`` (e.g. the pretrained policy's instruction
    vocabulary) only instructions in it are proposed — the policy must understand what it is asked.
    """

    def __init__(self, weights: Mapping[str, float] | None = None,
                 affordances: Mapping[str, tuple[Affordance, ...]] = AFFORDANCES,
                 geometry: ContactGeometry = ContactGeometry(), vocabulary=None):
        from dgacrl.envs.registry import TASKS

        self.weights = dict(DEFAULT_WEIGHTS if weights is None else weights)
        known = {a.task for affs in affordances.values() for a in affs}
        unknown = sorted(set(self.weights) - known)
        if unknown:
            raise ValueError(f"weights name task(s) {unknown} that no affordance runs; choose from {sorted(known)}.")
        if any(w < 0 for w in self.weights.values()) or sum(self.weights.values()) <= 0:
            raise ValueError(f"weights must be >= 0 with a positive sum, got {self.weights}.")
        missing = sorted(known - set(TASKS))
        if missing:
            raise ValueError(f"affordances run unknown task(s) {missing}; register them in envs.registry.TASKS.")
        self.affordances, self.geometry = dict(affordances), geometry
        self.vocabulary = None if vocabulary is None else set(vocabulary)
        self._tasks: dict[tuple, object] = {}

    def _task(self, task: str, kwargs: dict):
        from dgacrl.envs.registry import TASKS

        key = (task, tuple(sorted(kwargs.items())))
        if key not in self._tasks:
            self._tasks[key] = TASKS[task][0](**kwargs)
        return self._tasks[key]

    def candidates(self, env, obs: Mapping) -> list[tuple[SceneObject, Affordance, dict]]:
        """Every feasible (object, affordance, task_kwargs) of the scene in ``obs``."""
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
                    if self.vocabulary is not None and instruction_of(aff.task, kwargs) not in self.vocabulary:
                        continue
                    if self._feasible(env, obj, aff, kwargs, first):
                        out.append((obj, aff, kwargs))
        return out

    def _feasible(self, env, obj: SceneObject, aff: Affordance, kwargs: dict, first: dict) -> bool:
        task = self._task(aff.task, kwargs)
        if (hasattr(task, "layout_ok") and "cube" in first and "box" in first
                and not task.layout_ok(first["cube"].position[:2], first["box"].position[:2])):
            return False
        if env is not None:
            pos = self.contact(obj, aff, kwargs).position
            ws = env.unwrapped.embodiment.workspace
            if np.any(pos < np.asarray(ws.low)) or np.any(pos > np.asarray(ws.high)):
                return False
        return True

    def contact(self, obj: SceneObject, aff: Affordance, kwargs: dict) -> ContactTarget:
        """The contact target of ``aff`` on ``obj`` (see ``ContactGeometry``)."""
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

    def propose(self, env, obs: Mapping, rng: np.random.Generator) -> Proposal:
        cands = self.candidates(env, obs)
        if not cands:
            present = sorted({o.category for o in scene_objects(obs)})
            raise NoProposalError(f"No feasible interaction in this scene (objects: {present}, weights: "
                                  f"{self.weights}).")
        tasks = sorted({aff.task for _, aff, _ in cands})
        w = np.array([self.weights[t] for t in tasks], dtype=np.float64)
        task = tasks[int(rng.choice(len(tasks), p=w / w.sum()))]
        options = [c for c in cands if c[1].task == task]
        obj, aff, kwargs = options[int(rng.integers(len(options)))]
        return Proposal(task=task, task_kwargs=dict(kwargs), instruction=instruction_of(task, kwargs),
                        contact=self.contact(obj, aff, kwargs), object_index=obj.index, category=obj.category,
                        kind=aff.kind)


class NoProposalError(RuntimeError):
    """The proposer found nothing feasible to do in a scene (the collector draws another scene)."""
