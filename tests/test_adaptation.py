"""Autonomous robot adaptation: proposer, open-loop pre-contact, episode collection, f/V adaptation."""

import numpy as np
import pytest
import torch

from dgacrl import keys
from dgacrl.data.episode import list_episodes, load_episode, validate_tensordict
from dgacrl.improve.adaptation import (
    adapt_models,
    check_vocabulary,
    collect_adaptation_episodes,
)
from dgacrl.improve.precontact import AdaptationController, GripperExploration, GripperFilter
from dgacrl.improve.affordances import scene_objects
from dgacrl.improve.proposer import AffordanceProposer, NoProposalError

TINY_ARCH = {"layers": 1, "heads": 2, "width": 32}


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    """A tiny, randomly initialised bundle whose vocabulary holds every atomic instruction."""
    from dgacrl.data.windows import EpisodeWindows
    from dgacrl.improve.affordances import interaction_instructions
    from dgacrl.models.config import load_model_config
    from dgacrl.models.language import InstructionVocab
    from dgacrl.train.bundle import load_bundle, save_bundle
    from dgacrl.train.factory import (
        build_models,
        fit_on_dataset,
        models_config,
        window_config,
    )
    from tests.helpers import record_box_episodes

    root = tmp_path_factory.mktemp("adapt_bundle")
    paths = record_box_episodes(root / "data", 1, embodiment="franka", max_steps=30)
    vocab = InstructionVocab(interaction_instructions())
    arch = {"policy": {**TINY_ARCH, "enc_layers": 1, "flow_steps": 2}, "dynamics": {**TINY_ARCH, "flow_steps": 2},
            "value": {**TINY_ARCH, "enc_layers": 1}}
    mc = load_model_config("cpu", overrides={"shapes": {"history": 4, "chunk": 4}, **arch})
    window = window_config(mc)
    data = EpisodeWindows([load_episode(p) for p in paths], window, vocab)
    mc = models_config(mc, data.dims, vocab_size=len(vocab))
    torch.manual_seed(0)
    models = build_models(mc)
    fit_on_dataset(models, data)
    save_bundle(root / "models.pt", models, mc, window, vocab)
    return load_bundle(root / "models.pt")


def test_proposer_only_affords_present_objects_and_is_deterministic(franka_env):
    proposer = AffordanceProposer()
    obs, _ = franka_env.reset(seed=3)
    draws = [proposer.propose(franka_env, obs, np.random.default_rng(s)) for s in range(30)]
    again = [proposer.propose(franka_env, obs, np.random.default_rng(s)) for s in range(30)]
    assert [(p.task, p.task_kwargs) for p in draws] == [(p.task, p.task_kwargs) for p in again]
    assert all(np.array_equal(a.contact.position, b.contact.position) for a, b in zip(draws, again))
    assert len({p.task for p in draws}) >= 3
    # without the box in the scene (its token masked out) nothing box-related is proposed
    no_box = {**obs, keys.TOKEN_MASK: obs[keys.TOKEN_MASK].copy()}
    no_box[keys.TOKEN_MASK][1] = False
    tasks = {proposer.propose(franka_env, no_box, np.random.default_rng(s)).task for s in range(40)}
    assert tasks and tasks <= {"push", "lift", "move"}
    # a scene with nothing the table affords
    empty = {**obs, keys.TOKEN_MASK: np.zeros_like(obs[keys.TOKEN_MASK])}
    with pytest.raises(NoProposalError, match="No feasible interaction"):
        proposer.propose(franka_env, empty, np.random.default_rng(0))
    with pytest.raises(ValueError, match="no affordance runs"):
        AffordanceProposer(weights={"sweep": 1.0})


def test_contact_targets_lie_on_or_near_the_object(franka_env):
    proposer = AffordanceProposer()
    for seed in range(6):
        obs, _ = franka_env.reset(seed=seed)
        objects = scene_objects(obs)
        assert [o.category for o in objects] == ["cube", "box"]
        for s in range(10):
            p = proposer.propose(franka_env, obs, np.random.default_rng(s))
            obj = objects[p.object_index]
            assert obj.category == p.category
            dist = np.linalg.norm(p.contact.position[:2] - obj.centre[:2])
            if p.kind == "grasp":  # at the cube centre, open hand
                assert dist < 1e-6 and abs(p.contact.position[2] - obj.centre[2]) < 1e-6 and p.contact.closure == 0
            else:  # behind the object: outside its footprint, within standoff of its face
                d = np.array({"left": (0, 1), "right": (0, -1), "forward": (1, 0), "back": (-1, 0)}[
                    p.task_kwargs["direction"]], float)
                behind = (obj.centre[:2] - p.contact.position[:2]) @ d
                assert obj.support(d) < behind <= obj.support(d) + 0.04 + 1e-6
                assert abs(p.contact.position[2] - obj.centre[2]) < 0.01


def test_open_loop_approach_reaches_contact_on_franka(franka_env):
    proposer = AffordanceProposer()
    kinds = set()
    for seed in range(5):
        obs, _ = franka_env.reset(seed=seed)
        p = proposer.propose(franka_env, obs, np.random.default_rng(seed))
        ctl = AdaptationController(p.contact, variation_seed=seed)  # no policy: stop after pre-contact
        top = max(o.top for o in scene_objects(obs))
        travel_heights, miss_heights = [], []
        for _ in range(80):
            if ctl.pre_contact_done:
                break
            action = ctl.act(obs)
            if ctl.phase in ("miss_descend", "reapproach"):  # a near-miss stops above every object
                miss_heights.append(float(obs[keys.WRIST][2]))
            elif ctl.phase != "descend":  # collision-avoiding: travel above every object
                travel_heights.append(float(obs[keys.WRIST][2]))
            obs, _, _, _, info = franka_env.step(action)
            assert not info[keys.INVALID]
        assert ctl.pre_contact_done and min(travel_heights) > top + 0.05
        assert min(miss_heights, default=1.0) > top + 0.03
        wrist = obs[keys.WRIST]
        assert np.linalg.norm(wrist[:3] - p.contact.position) < 0.012
        yaw = np.arctan2(wrist[4], wrist[3])
        assert abs(np.angle(np.exp(1j * (yaw - p.contact.yaw)))) < 0.15
        kinds.add(p.kind)
    assert kinds == {"grasp", "push"}
    with pytest.raises(RuntimeError, match="no policy"):
        ctl.act(obs)


def test_gripper_filter_is_a_first_order_low_pass():
    f = GripperFilter(alpha=0.5, initial=0.0)
    assert [f(1.0) for _ in range(3)] == [0.5, 0.75, 0.875]
    assert GripperFilter(alpha=1.0)(0.3) == 0.3
    with pytest.raises(ValueError, match="alpha"):
        GripperFilter(alpha=0.0)


class _Actor:
    """A stand-in policy: always commands closure ``c`` (``history.push`` as PolicyActor's)."""

    def __init__(self, c):
        self.c, self.history = c, type("H", (), {"push": lambda self, obs: None})()

    def reset(self):
        pass

    def act(self, obs):
        a = np.zeros(20, np.float32)
        a[9] = a[19] = self.c
        return a


def test_gripper_exploration_flips_the_policys_closure_for_a_few_steps(franka_env):
    p = AffordanceProposer().propose(franka_env, franka_env.reset(seed=0)[0], np.random.default_rng(0))
    closures, ctl = [], None
    for prob in (0.0, 0.2):
        ctl = AdaptationController(p.contact, _Actor(1.0), gripper_alpha=1.0, variation_seed=3,
                                   explore=GripperExploration(prob, (2, 4)))
        ctl.reset()
        ctl.expert = type("Done", (), {"done": True, "counts": {}})()  # skip pre-contact: policy phase only
        closures.append(np.array([ctl.act({keys.WRIST: np.zeros(20)})[9] for _ in range(200)]))
    flipped = closures[1] == 0.0
    assert 0 < ctl.flips == ctl.variation["gripper_flip"] and flipped.any() and not flipped.all()
    runs = np.diff(np.flatnonzero(np.diff(np.r_[0, flipped.astype(int), 0])))[::2]  # lengths of the flipped runs
    assert runs.min() >= 2 and (closures[0] == 1.0).all()
    ctl.reset()  # the same events again after a reset (drawn from the episode's variation seed)
    ctl.expert = type("Done", (), {"done": True, "counts": {}})()
    assert np.array_equal([ctl.act({keys.WRIST: np.zeros(20)})[9] for _ in range(200)], closures[1])
    for bad in ({"prob": 1.5}, {"prob": 0.1, "steps": (0, 2)}, {"prob": 0.1, "steps": (4, 2)}):
        with pytest.raises(ValueError, match="gripper exploration"):
            GripperExploration(**bad)


def test_collect_episodes_valid_deterministic_and_resumable(bundle, tmp_path):
    models, info = bundle
    eps = collect_adaptation_episodes(models, info, 2, seed=7, out_dir=tmp_path / "adapt")
    assert len(eps) == 2 and eps.stats["episodes"] == 2
    for td, meta in eps:
        validate_tensordict(td, meta)
        assert meta["source"] == "adaptation" and meta["embodiment"] == "franka"
        assert meta["instruction"] in info["vocab"] and isinstance(meta["success"], bool)
        assert meta["proposal"]["task"] == meta["task"] and "contact" in meta["proposal"]
        assert 0 < meta["pre_contact_steps"] < meta["length"]
        assert set(meta["variation"]) == {"retarget", "closure_early", "closure_late", "near_miss", "regrasp",
                                          "drop", "gripper_flip"}
    assert eps.stats["variation"]["retarget"] == sum(m["variation"]["retarget"] for _, m in eps)
    again = collect_adaptation_episodes(models, info, 1, seed=7)
    assert again[0][1]["instruction"] == eps[0][1]["instruction"]
    assert torch.equal(again[0][0][keys.ACTION], eps[0][0][keys.ACTION])
    # resumable: a second call continues the numbering and reproduces what one call would have made
    more = collect_adaptation_episodes(models, info, 1, seed=7, out_dir=tmp_path / "adapt")
    assert more[0][1]["index"] == 2 and len(list_episodes(tmp_path / "adapt")) == 3
    td, meta = load_episode(list_episodes(tmp_path / "adapt")[2])
    assert meta["source"] == "adaptation" and (tmp_path / "adapt" / "adaptation.json").is_file()


def test_adapt_models_trains_dynamics_and_value_not_policy(bundle, tmp_path):
    from dgacrl.train.bundle import load_bundle

    models, info = bundle
    eps = collect_adaptation_episodes(models, info, 2, seed=1)
    before = {n: {k: v.clone() for k, v in m.state_dict().items()} for n, m in models.items()}
    models, log_dir = adapt_models(models, eps, info, steps=3, batch_size=8, out=tmp_path / "run")
    for name in ("dynamics", "value"):
        after = models[name].state_dict()
        assert any(not torch.equal(before[name][k], after[k]) for k in after), name
    assert all(torch.equal(before["policy"][k], v) for k, v in models["policy"].state_dict().items())
    assert all(p.requires_grad for p in models["policy"].parameters())
    assert log_dir and (tmp_path / "run" / "logs").is_dir()
    _, adapted_info = load_bundle(tmp_path / "run" / "models.pt")
    assert adapted_info["extra"]["stage"] == "adapt" and adapted_info["extra"]["td_weight"] == 10.0


def test_vocabulary_mismatch_is_a_clear_error(bundle, tmp_path):
    from dgacrl.models.language import InstructionVocab

    models, info = bundle
    lift_only = AffordanceProposer(weights={"lift": 1.0})
    eps = collect_adaptation_episodes(models, info, 1, seed=2, proposer=lift_only)
    assert eps[0][1]["instruction"] == "lift the cube"
    small = {**info, "vocab": InstructionVocab(["put the cube in the box"])}
    with pytest.raises(ValueError, match=r"\['lift the cube'\] that the bundle's vocabulary lacks"):
        adapt_models(models, eps, small, steps=1, out=tmp_path / "x")
    with pytest.raises(ValueError, match=r"lacks \(it has 1"):
        check_vocabulary(["lift the cube"], small["vocab"])
    with pytest.raises(ValueError, match="vocabulary lacks"):
        collect_adaptation_episodes(models, small, 1, seed=0, proposer=lift_only)


def test_proposer_restricted_to_the_policy_vocabulary():
    import numpy as np

    from dgacrl.envs import make_env
    from dgacrl.improve.proposer import AffordanceProposer, NoProposalError

    env = make_env("box", "franka")
    obs, _ = env.reset(seed=3)
    only = "put the cube in the box"
    proposer = AffordanceProposer(vocabulary=[only])
    for i in range(5):
        assert proposer.propose(env, obs, np.random.default_rng(i)).instruction == only
    import pytest

    with pytest.raises(NoProposalError):
        AffordanceProposer(vocabulary=["open the drawer"]).propose(env, obs, np.random.default_rng(0))


def test_pre_contact_variation_retargets_misses_and_still_reaches_the_contact(franka_env):
    from dgacrl.improve.precontact import PreContactConfig

    proposer = AffordanceProposer()
    every = PreContactConfig(retarget_prob=1.0, near_miss_prob=1.0)
    off = PreContactConfig(retarget_prob=0.0, near_miss_prob=0.0)
    for seed in range(3):
        obs0, _ = franka_env.reset(seed=seed)
        p = proposer.propose(franka_env, obs0, np.random.default_rng(seed))
        top = max(o.top for o in scene_objects(obs0))
        for cfg in (every, off):
            obs, _ = franka_env.reset(seed=seed)
            ctl = AdaptationController(p.contact, cfg=cfg, variation_seed=seed)
            phases = []
            for _ in range(120):
                if ctl.pre_contact_done:
                    break
                obs, _, _, _, info = franka_env.step(ctl.act(obs))
                phases.append(ctl.phase)
                assert not info[keys.INVALID]
                if ctl.phase in ("miss_descend", "reapproach"):
                    assert obs[keys.WRIST][2] > top + 0.03
            assert ctl.pre_contact_done
            assert np.linalg.norm(obs[keys.WRIST][:3] - p.contact.position) < 0.012
            if cfg is every:
                assert ctl.variation["near_miss"] == 1 and ctl.variation["retarget"] >= 1
                assert phases.index("miss_descend") < phases.index("reapproach") < phases.index("descend")
            else:
                assert all(c == 0 for c in ctl.variation.values()) and "miss_descend" not in phases
    with pytest.raises(ValueError, match=r"PreContactConfig.near_miss_prob must be a probability in \[0, 1\]"):
        PreContactConfig(near_miss_prob=-0.5)
    with pytest.raises(ValueError, match=r"PreContactConfig.near_miss_clearance must be >= 0 m"):
        PreContactConfig(near_miss_clearance=-0.01)
