"""Expert corrections at failed states: the DAgger ceiling of DGAC's relabeling. **An analysis tool of
simulation, not the method** (no human or expert is asked anything in the loop).

DGAC replaces the chunk of a failed state ``o_t`` by a better one. Its best case is the chunk the
teleoperation expert would have given there: restore ``o_t`` (``sim_scorer.Replay``), resume the scripted
expert at the phase of the state's subgoal (``RESUME_PHASE``) and let it act ``H`` steps closed loop. Training
on the demos plus these chunks measures what a perfect selection at DGAC's states could give the policy;
letting the expert go on to the episode's end says which failed states one could still turn into a success
within the budget (``recovered``), the recoverability ground truth of the similarity gate.

``controller="planner"`` replaces the expert by a correction a robot could plan without one
(``PlannedCorrection``): the autonomous adaptation's pre-contact motion (``improve/precontact.py``) to the
contact the affordance proposer gives the episode's instruction, then closing on a grasp. It asks whether a
valid correction in another style than the demos' is worth supervision.

Where to resume (``resume``): ``"subgoal"`` starts the subgoal's first phase (a missed grasp re-approaches from
the hover point); ``"state"`` starts the phase the demonstrations are in at such a state (a hand already in
the cone above the object descends), so the corrections agree with the demos where the states look alike —
a Markovian expert, as DAgger assumes.

Used by ``tools/extraction_study.py --oracle expert``.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import numpy as np
import torch

from dgacrl import keys
from dgacrl.data.windows import EpisodeWindows
from dgacrl.geometry import close_hands

#: per task, the expert phase (``Phase.name``) resumed at each subgoal index (``TaskStatus.subgoal``)
RESUME_PHASE = {"box": ("approach", "transport", "lower")}
#: ``resume="state"``: a hand within this xy distance (m) of the object and below hover + tolerance descends
#: (the failing Box policy misses its grasps 2-5 cm off the object: ``tools/extraction_study.py --oracle``)
DESCEND_RADIUS = 0.05
RESUMES = ("subgoal", "state")
#: who gives the corrections: the task's scripted expert, or the adaptation controller's planned motion
CONTROLLERS = ("expert", "planner")


@dataclass
class OracleStats:
    """What ``expert_corrections`` did."""

    states: int  # failed states asked for
    corrected: int  # states given an expert chunk (not the episode's terminal frame)
    recovered: int  # states from which the expert, going on, succeeds within the episode's budget
    recovered_by_subgoal: dict[int, list[int]]  # subgoal -> [recovered, corrected]
    seconds: float
    controller: str = "expert"
    unplanned: int = 0  # planner: states whose scene affords no contact for the instruction (left unrelabeled)

    def as_dict(self) -> dict:
        d = asdict(self)
        d["recovered_by_subgoal"] = {str(k): v for k, v in self.recovered_by_subgoal.items()}
        return d


def chunk_distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``a, b [R, H, 20] -> [R]``: mean over the chunk of the distance (m) between hand 0's commanded positions."""
    return (a[..., 0:3] - b[..., 0:3]).norm(dim=-1).mean(-1)


#: ``chunk_pose_distance``'s exchange rates: metres per radian of hand rotation and per unit of closure
METRES_PER_RADIAN = 0.05
METRES_PER_CLOSURE = 0.05


def chunk_pose_distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``a, b [R, H, 20] -> [R]`` (m): ``chunk_distance`` plus hand 0's mean geodesic rotation angle and mean
    closure gap over the chunk, at ``METRES_PER_RADIAN`` and ``METRES_PER_CLOSURE`` (1 rad or a full closure
    count as 5 cm): two chunks at the same positions that turn or close the hand differently are not the same."""
    from dgacrl.geometry import CLOSURE, HAND_DIM, pose_distance

    _, angle = pose_distance(a[..., :HAND_DIM], b[..., :HAND_DIM])
    closure = (a[..., CLOSURE] - b[..., CLOSURE]).abs()
    return chunk_distance(a, b) + METRES_PER_RADIAN * angle.mean(-1) + METRES_PER_CLOSURE * closure.mean(-1)


#: name -> distance between chunks ``[R, H, 20]`` (m), for the analysis tools' ``--distance``
DISTANCES = {"position": chunk_distance, "pose": chunk_pose_distance}


def nearest_reference(transform, td, target: torch.Tensor, distance=chunk_distance) -> torch.Tensor:
    """``[B]`` bank rows: for each failed state of ``td [B]``, the frame of ``transform``'s reference bank
    (``DGACTransform`` with ``candidate_source="references"``) whose chunk, moved onto the state
    (``transform.reference_chunk``), is nearest ``target [B, H, 20]`` (e.g. the expert's chunks) by ``distance``."""
    m = transform.bank_size
    out = torch.empty(td.batch_size[0], dtype=torch.long)
    for i in range(len(out)):
        moved = transform.reference_chunk(td[i : i + 1].expand(m), torch.arange(m))
        out[i] = distance(moved, target[i : i + 1].expand(m, -1, -1)).argmin()
    return out


def resume_expert(env, subgoal: int, obs: dict | None = None, resume: str = "subgoal"):
    """The task's scripted expert (noise 0) set to the phase that ``RESUME_PHASE`` gives ``subgoal``; with
    ``resume="state"`` (needs ``obs``) a hand already above the object (``DESCEND_RADIUS``) descends."""
    from dgacrl.experts import make_expert
    from dgacrl.experts.waypoints import token_pose

    if resume not in RESUMES:
        raise ValueError(f"Unknown oracle resume {resume!r}; choose one of {list(RESUMES)}.")

    task = env.unwrapped.task
    if task.name not in RESUME_PHASE:
        raise ValueError(f"The expert oracle knows where to resume the {sorted(RESUME_PHASE)} experts only, not "
                         f"{task.name!r}: add its subgoal -> phase names to RESUME_PHASE (dgacrl/improve/oracle.py).")
    expert = make_expert(env, noise=0.0, seed=0)
    phase = RESUME_PHASE[task.name][min(int(subgoal), len(RESUME_PHASE[task.name]) - 1)]
    if resume == "state" and phase == "approach":
        approach = next(p for p in expert.phases if p.name == "approach")
        hover, _, _ = approach.waypoint(obs)
        hand = np.asarray(obs[keys.WRIST][:3], dtype=np.float64)
        obj, _ = token_pose(obs, 0)
        if np.linalg.norm(hand[:2] - obj[:2]) < DESCEND_RADIUS and hand[2] < hover[2] + approach.tol:
            phase = "descend"
    expert.start_at(phase)
    return expert


class PlannedCorrection:
    """``act(obs) -> [20]``: the pre-contact motion of autonomous adaptation (``AdaptationController`` without a
    policy, its action variation off) from ``obs`` to ``contact``; once there, a grasp contact (closure 0) closes the
    hand and holds, any other contact holds. Planned from the observation alone (the affordance proposer reads the
    object tokens), so a robot could make it; its motion (rise to a safe height, over, down) is not the demos'."""

    def __init__(self, contact, motion: dict | None = None):
        """``motion``: ``PreContactConfig`` settings of the motion (its action variation is always off)."""
        from dgacrl.improve.precontact import AdaptationController, PreContactConfig

        self.contact = contact
        cfg = PreContactConfig(**{**(motion or {}), "retarget_prob": 0.0, "near_miss_prob": 0.0})
        self.controller = AdaptationController(contact, None, cfg)
        self._last: np.ndarray | None = None

    @classmethod
    def plan(cls, env, obs: dict, instruction: str, motion: dict | None = None) -> "PlannedCorrection | None":
        """The correction towards the first contact ``AffordanceProposer`` affords ``instruction`` in the scene of
        ``obs`` (``env`` shows the scene); None when none is feasible there (e.g. the object already in the hand)."""
        from dgacrl.improve.proposer import AffordanceProposer

        contacts = [c.contact for c in AffordanceProposer().candidates(env, obs) if c.instruction == instruction]
        return cls(contacts[0], motion) if contacts else None

    def act(self, obs: dict) -> np.ndarray:
        ctl = self.controller
        if ctl.expert is None or not ctl.pre_contact_done:
            action = ctl.act(obs)  # the planned motion's command; on its last step the command that reaches the contact
        else:
            action = (self._last if self._last is not None else np.asarray(obs[keys.WRIST], np.float32)).copy()
        if ctl.pre_contact_done and self.contact.closure == 0.0:
            action = close_hands(action)  # a grasp: close at the contact
        self._last = action
        return action


def expert_corrections(env, all_set: EpisodeWindows, index: torch.Tensor, to_end: bool = True,
                       resume: str = "subgoal", controller: str = "expert",
                       planner: dict | None = None) -> tuple[dict, OracleStats]:
    """The expert's chunk at each failed window of ``all_set`` (global window ``index [R]``).

    ``env``: the run's gymnasium env (a ``ManipulationEnv``, deterministic replay). Returns ``relabels`` in
    ``iteration.repair_failed_states``' format — ``index [R]``, ``action_chunk [R, H, 20]`` (the expert's
    commands; padded with its last one where the episode ended inside the chunk), ``repaired [R]`` (False
    only for terminal frames), ``value_gain [R]`` (zeros: nothing is scored) — plus ``recovered [R]`` and the
    stats. ``to_end``: let the expert go on after the chunk to see whether the state is recoverable; ``resume``:
    where the expert starts (``resume_expert``); ``controller="planner"``: ``PlannedCorrection`` of the episode's
    instruction instead of the expert (states where it plans nothing stay unrelabeled, counted as ``unplanned``), its
    motion set by ``planner`` (``PreContactConfig`` settings; None: the adaptation controller's own)."""
    from dgacrl.improve.sim_scorer import Replay

    if controller not in CONTROLLERS:
        raise ValueError(f"Unknown correction controller {controller!r}; choose one of {list(CONTROLLERS)}.")

    t0 = time.perf_counter()
    horizon = all_set.cfg.chunk
    base = env.unwrapped
    ep_of, step_of = all_set.frame_episode[index], all_set.frame_step[index]
    order = sorted(range(len(index)), key=lambda r: (int(ep_of[r]), int(step_of[r])))  # one replay per episode
    chunks = torch.zeros(len(index), horizon, 20)
    repaired = torch.zeros(len(index), dtype=torch.bool)
    recovered = torch.zeros(len(index), dtype=torch.bool)
    subgoals = torch.zeros(len(index), dtype=torch.long)
    replay = Replay(env, all_set)
    unplanned = 0
    for r in order:
        snap = replay.at(int(ep_of[r]), int(step_of[r]))
        if snap.done:
            continue
        status = base.task.evaluate(base.model, base.data, base.embodiment)
        subgoals[r] = status.subgoal
        if controller == "planner":
            expert = PlannedCorrection.plan(env, snap.obs, all_set.metas[int(ep_of[r])]["instruction"], planner)
            if expert is None:
                unplanned += 1
                continue
        else:
            expert = resume_expert(env, status.subgoal, snap.obs, resume)
        obs, ended, actions = snap.obs, False, []
        while not ended and (to_end or len(actions) < horizon):
            action = expert.act(obs)
            obs, _, terminated, truncated, info = env.step(action)
            actions.append(action)
            ended = terminated or truncated or bool(info[keys.INVALID])
            recovered[r] = bool(terminated and not info[keys.INVALID])
        chunk = np.stack(actions[:horizon] + [actions[min(len(actions), horizon) - 1]] * (horizon - len(actions)))
        chunks[r] = torch.from_numpy(chunk)
        repaired[r] = True
    by_subgoal = {int(g): [int((recovered & repaired & (subgoals == g)).sum()), int((repaired & (subgoals == g)).sum())]
                  for g in torch.unique(subgoals[repaired]).tolist()}
    stats = OracleStats(states=len(index), corrected=int(repaired.sum()), recovered=int(recovered.sum()),
                        recovered_by_subgoal=by_subgoal, seconds=time.perf_counter() - t0, controller=controller,
                        unplanned=unplanned)
    relabels = {"index": index, "action_chunk": chunks, "repaired": repaired, "value_gain": torch.zeros(len(index)),
                "recovered": recovered}
    return relabels, stats
