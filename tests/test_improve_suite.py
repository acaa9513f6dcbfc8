"""The self-improvement pipeline on the task suite beyond Box: Sweep (Franka) and a Stretch task end to end
on tiny settings with one shared human-pretrained model, the proposer on every suite scene, bad input."""

import json

import numpy as np
import pytest

from dgacrl import keys
from dgacrl.cli import main
from dgacrl.config import ImproveConfig
from dgacrl.improve.affordances import InteractionCriterion, scene_objects
from dgacrl.improve.proposer import AffordanceProposer
from tests.test_improve import PROFILE
from tests.test_pretrain import TINY

#: the suite's (task, robot) pairs beyond Box
SUITE = [("sweep", "franka"), ("socks", "stretch"), ("kitchen", "stretch"), ("microwave", "stretch"),
         ("table", "stretch"), ("basketball", "stretch")]
#: a human corpus of two suite tasks, recorded and pretrained by the pipeline itself (3 episodes, 2 steps)
MIXTURE = "human_mixture=[sweep,table]"
FAST = [*TINY, *PROFILE, "profile.human_episodes=3", "profile.pretrain_steps=2", "profile.adapt_episodes=1",
        "profile.eval_episodes=1", "model.policy.flow_steps=2", "model.dynamics.flow_steps=2",
        "dgac.delta_v=2.0", "dgac.delta_s=0.0"]


@pytest.fixture(scope="module")
def suite_runs(tmp_path_factory):
    """The suite table's command (docs/improvement.md) on two tasks: one Hydra multirun over Sweep and Table with
    ``robot=auto`` (the Franka, then the Stretch) and one cache, so the second run reuses the model the first one
    recorded and pretrained -> (root, {(task, robot): (run dir, results)})."""
    root = tmp_path_factory.mktemp("suite")
    main(["improve", "-m", "task=sweep,table", "method=dgac", f"cache={root / 'cache'}",
          f"hydra.sweep.dir={root / 'multi'}", *FAST, MIXTURE])
    runs = {}
    for path in (root / "multi").rglob("results.json"):
        res = json.loads(path.read_text())
        runs[(res["task"], res["robot"])] = (path.parent, res)
    return root, runs


def _adaptation_metas(cache, robot):
    return [json.loads(p.read_text()) for p in sorted(cache.glob(f"adapt_{robot}_*/episodes/*/episode.json"))]


def test_sweep_and_a_stretch_task_run_to_results_with_one_pretrained_model(suite_runs):
    import tools.make_table as make_table
    from dgacrl.train.bundle import load_bundle

    root, runs = suite_runs
    assert set(runs) == {("sweep", "franka"), ("table", "stretch")}  # robot=auto: each task's robot
    for (task, robot), (out, res) in runs.items():
        assert res["task"] == task and res["robot"] == robot and set(res["stages"]) == {"bc", "iter1"}
        assert 0 <= res["final"]["success_rate"] <= 1 and res["eval_episodes"] == 1
        d = res["dgac"]  # thresholds disabled: every failed state is repaired
        assert d["failed_states"] > 0 and d["repaired"] == d["failed_states"]
        assert (out / "final_policy.pt").is_file() and (out / "report.md").is_file()
    table = make_table.main([str(root / "multi")])  # the suite table: a column per task and their average
    assert table.splitlines()[0] == "| method | sweep/franka | table/stretch | average |"
    assert table.splitlines()[2].startswith("| dgac (human_mixture=[sweep,table]) |")
    bundles = list((root / "cache").glob("pretrain_*/models.pt"))
    assert len(bundles) == 1  # one human-pretrained model serves both robots
    vocab = load_bundle(bundles[0])[1]["vocab"]
    assert {"sweep the objects into the dustpan", "wipe the stain off the table with the sponge"} <= set(vocab)
    # each robot adapted in the scenes it runs that the corpus covers, on the scene's task instruction
    for robot, scene in (("franka", "sweep"), ("stretch", "table")):
        metas = _adaptation_metas(root / "cache", robot)
        assert len(metas) == 1 and metas[0]["scene"] == scene and metas[0]["embodiment"] == robot
        assert metas[0]["instruction"] in vocab and metas[0]["proposal"]["interaction"] == "task"
        assert 0 < metas[0]["pre_contact_steps"] < metas[0]["length"]


@pytest.mark.parametrize(("task", "robot"), SUITE)
def test_proposer_affords_what_each_suite_scene_holds(task, robot):
    from dgacrl.envs import make_env

    expected = {  # instructions every episode of the scene offers (its initial state) / never offers
        "sweep": ({"pick up the brush", "sweep the objects into the dustpan"}, {"push the cube to the left"}),
        "socks": ({"pick up the sock", "close the drawer", "put the socks in the drawer and close it"},
                  {"open the drawer"}),
        "kitchen": ({"press the button", "pick up the vegetable"}, {"close the lid"}),
        "microwave": ({"open the door"}, {"pick up the drink", "close the door"}),  # the drink is inside
        "table": ({"pick up the sponge", "wipe the stain off the table with the sponge"}, set()),
        "basketball": ({"pick up the ball", "put the ball through the hoop"}, {"push the box to the left"}),
    }[task]
    env = make_env(task, robot)
    proposer = AffordanceProposer()
    ws = env.unwrapped.embodiment.workspace
    for seed in range(2):
        obs, _ = env.reset(seed=seed)
        cands = proposer.candidates(env, obs)
        said = {c.instruction for c in cands}
        assert expected[0] <= said and not expected[1] & said, said
        for c in cands:  # every contact reachable, on an object that affords it
            assert np.all(c.contact.position >= ws.low) and np.all(c.contact.position <= ws.high)
            assert c.obj.category in proposer.scene_affordances and c.task == task
            if c.aff.kind == "grasp":
                assert np.allclose(c.contact.position[:2], c.obj.centre[:2]) and c.contact.closure == 0.0
            assert (c.criterion is None) == (c.aff.task == "task")
        # nothing for furniture, containers and the stain
        assert not {c.obj.category for c in cands} & {"basket", "dustpan", "sofa", "hoop", "stain", "plate", "sink"}
        # restricted to a vocabulary holding only the task: the task from every afforded contact
        only = AffordanceProposer(vocabulary=[env.unwrapped.instruction])
        p = only.propose(env, obs, np.random.default_rng(seed))
        assert p.instruction == env.unwrapped.instruction and p.task == task and p.criterion is None
    env.close()


def test_articulated_parts_are_pushed_or_pulled_along_their_joint():
    import mujoco

    from dgacrl.envs import make_env

    env = make_env("microwave", "stretch")
    obs, _ = env.reset(seed=0)
    proposer = AffordanceProposer()
    door, tab = (next(o for o in scene_objects(obs) if o.category == c) for c in ("door", "handle"))
    pull = next(c for c in proposer.candidates(env, obs) if c.instruction == "open the door")
    # the closed door is opened by pinching its pull tab, fingers straddling it along the pull (-x)
    assert pull.aff.kind == "pull" and np.allclose(pull.contact.position[:2], tab.centre[:2])
    assert abs(np.cos(pull.contact.yaw)) < 1e-6 and pull.contact.closure == 0.0
    # swing the door open: now it can be closed by pushing its free edge back, no longer opened
    base = env.unwrapped
    base.data.qpos[base.model.jnt_qposadr[base.model.joint("microwave/hinge").id]] = 1.5
    mujoco.mj_forward(base.model, base.data)
    obs = base._observation()
    said = {c.instruction: c for c in proposer.candidates(env, obs)}
    assert "open the door" not in said and said["close the door"].aff.kind == "push"
    close = said["close the door"].contact
    assert close.closure == 1.0 and np.linalg.norm(close.position[:2] - door.centre[:2]) > 0.05
    env.close()
    # the Socks drawer (open) is closed by pushing its front panel along +x from in front of it
    env = make_env("socks", "stretch")
    obs, _ = env.reset(seed=0)
    drawer = scene_objects(obs)[0]
    c = next(c for c in proposer.candidates(env, obs) if c.instruction == "close the drawer")
    assert c.contact.position[0] < drawer.centre[0] - drawer.half_extent[0] and abs(c.contact.position[1]) < 0.02
    env.close()


def test_interaction_criterion_reads_the_tokens():
    tokens = np.zeros((2, 45), np.float32)
    obs = {keys.TOKENS: tokens}
    pick = InteractionCriterion("pick", 0, (0.3, 0.0, 0.02), 0.05, 80)
    move = InteractionCriterion("move", 0, (0.3, 0.0, 0.02), 0.06, 120, {"direction": "left"})
    close = InteractionCriterion("close", 1, (0.4, 0.0, 0.03), 0.05, 80)
    tokens[0, :3] = (0.3, 0.0, 0.06)
    tokens[1, -1] = 0.5
    assert not pick.success(obs) and not move.success(obs) and not close.success(obs)
    tokens[0, :3] = (0.31, 0.08, 0.08)  # lifted 6 cm, moved 8 cm to the left (+y)
    tokens[1, -1] = 0.01
    assert pick.success(obs) and move.success(obs) and close.success(obs)


def test_atomic_interaction_episode_in_a_suite_scene(suite_runs):
    """With a vocabulary holding an atomic instruction of the Table scene the episode runs in the
    scene's env under the interaction's own success criterion and time limit."""
    from dgacrl.improve.adaptation import collect_adaptation_episodes
    from dgacrl.models.language import InstructionVocab
    from dgacrl.train.bundle import load_bundle

    root, _ = suite_runs
    models, info = load_bundle(next((root / "cache").glob("pretrain_*/models.pt")))
    # relabel the bundle's 2 instruction ids: id 0 now means "pick up the sponge" (a test of the mechanics)
    info = {**info, "vocab": InstructionVocab(["pick up the sponge", *list(info["vocab"])[1:]])}
    eps = collect_adaptation_episodes(models, info, 1, embodiment="stretch", seed=3, scenes=["table"],
                                      proposer=AffordanceProposer(weights={"pick": 1.0}, vocabulary=info["vocab"]))
    td, meta = eps[0]
    assert meta["instruction"] == "pick up the sponge" and meta["task"] == "table" and meta["scene"] == "table"
    assert meta["proposal"]["criterion"]["interaction"] == "pick" and meta["length"] <= 81
    assert float(td[keys.REWARD][-1]) == (1.0 if meta["success"] else -1.0)


def test_bad_input_is_a_clear_error(suite_runs, tmp_path):
    from dgacrl.improve.adaptation import adaptation_scenes, collect_adaptation_episodes
    from dgacrl.improve.loop import pretrain_cache_key
    from dgacrl.models.language import InstructionVocab
    from dgacrl.train.bundle import load_bundle

    def improve(*args):
        main(["improve", f"out={tmp_path}/o", f"hydra.run.dir={tmp_path}/h", *args])

    with pytest.raises(SystemExit, match=r"task='socks' does not run on robot='franka'; choose robot from \['stretch'"):
        improve("task=socks", "robot=franka")
    with pytest.raises(SystemExit, match="Unknown task='laundry'"):
        improve("task=laundry")
    with pytest.raises(SystemExit, match=r"human_mixture=\['box'\] records no episode of task='socks'"):
        improve("task=socks", "robot=stretch", "human_mixture=[box]")
    with pytest.raises(SystemExit, match=r"human_mixture: mixture has unknown task\(s\) \['laundry'\]"):
        improve("task=socks", "robot=stretch", "human_mixture=[laundry]")
    root, _ = suite_runs
    bundle = next((root / "cache").glob("pretrain_*/models.pt"))
    with pytest.raises(SystemExit, match="does not know the instruction of task='box'"):
        improve("task=box", f"pretrained={bundle}", *TINY)
    with pytest.raises(ValueError, match="No adaptation scene for robot 'stretch'"):
        adaptation_scenes("stretch", InstructionVocab(["put the cube in the box"]))
    models, info = load_bundle(bundle)
    with pytest.raises(ValueError, match=r"scenes=\['box'\] invalid on 'stretch'"):
        collect_adaptation_episodes(models, info, 1, embodiment="stretch", scenes=["box"])
    with pytest.raises(ValueError, match=r"Nothing to propose on 'franka' in scene\(s\) \['sweep'\]"):
        collect_adaptation_episodes(models, info, 1, embodiment="franka", scenes=["sweep"],
                                    proposer=AffordanceProposer(weights={"open": 1.0}))
    # one model for every task: [all] (the default beyond Box) keys the same pretraining for both robots;
    # Box keeps its Box-family corpus
    sweep, socks = ImproveConfig(task="sweep", out="o"), ImproveConfig(task="socks", robot="stretch", out="o",
                                                                        human_mixture=["all"])
    box = ImproveConfig(out="o")
    assert pretrain_cache_key(sweep) == pretrain_cache_key(socks) != pretrain_cache_key(box)
    assert box.human_mixture_weights() == {"box": 0.3, "push": 0.2, "lift": 0.15, "move": 0.2, "push_box": 0.15}
