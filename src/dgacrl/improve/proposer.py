"""Instruction proposers for autonomous robot adaptation (paper, Sec. "Autonomous Robot Adaptation").

A proposer looks at a scene and proposes one plausible atomic interaction: the task env to run, its
instruction string (exactly the string of the human-video corpus, so the pretrained policy knows it) and
the contact target the pre-contact motion should reach. In the paper a VLM proposes the instruction and
VidBot's affordance model finds the contact region; ``AffordanceProposer`` stands in for both with
affordance tables over object categories (``improve/affordances.py``) and contact geometry derived from the
object pose and, for articulated parts, the joint (docs/adaptation.md):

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
from dataclasses import replace
from typing import NamedTuple

import numpy as np

from dgacrl.envs.tasks.interactions import DIRECTIONS
from dgacrl.experts.waypoints import grasp_yaw
from dgacrl.improve.affordances import (
    AFFORDANCES,
    BOX_SCENES,
    DEFAULT_WEIGHTS,
    OPEN_FROM_ABOVE,
    SCENE_AFFORDANCES,
    SCENE_INTERACTIONS,
    TASK_PROPOSAL,
    Affordance,
    ContactGeometry,
    ContactTarget,
    InteractionCriterion,
    Proposal,
    SceneObject,
    instruction_of,
    joint_frame,
    scene_choices,
    scene_instruction,
    scene_objects,
    scene_of,
    task_choices,
)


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
            if aff.kind == "pull":  # pinch the pull tab on the face that leads the motion, across its thickness
                return ContactTarget(g.drawer_tab(obj, _unit(d[:2])), _across_yaw(d, obj.yaw), 0.0), touched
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
