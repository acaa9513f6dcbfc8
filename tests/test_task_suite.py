"""Every task of the paper's suite on every embodiment it runs on: registered ids, TorchRL specs, bad input,
instability, and the human-video recorder covering each task's interaction family with the hand."""

import gymnasium as gym
import numpy as np
import pytest
from torchrl.envs.utils import check_env_specs

from dgacrl import keys
from dgacrl.config import TASK_SUITE, ExpertSuccessConfig, RecordHumanConfig
from dgacrl.envs import make_env, make_torchrl_env
from dgacrl.envs.registry import EMBODIMENTS, TASKS, env_id
from dgacrl.envs.tasks.suite_interactions import SUITE_INTERACTIONS
from dgacrl.experts import EXPERTS
from dgacrl.experts import human_recorder as hr
from tests.helpers import pose_action

PAIRS = ExpertSuccessConfig(tasks=["suite"]).cells()
ROBOT_OF = {"box": "franka", "sweep": "franka", "socks": "stretch", "kitchen": "stretch",
            "microwave": "stretch", "table": "stretch", "basketball": "stretch"}


def test_the_suite_is_complete():
    assert set(TASK_SUITE) <= set(TASKS) and set(TASK_SUITE) <= set(EXPERTS)
    for task in TASK_SUITE:  # each task runs on its paper robot and on the hand (human videos)
        assert set(TASKS[task][1]) == {ROBOT_OF[task], "hand"}
    assert "stretch" in EMBODIMENTS


def test_the_issues_gym_ids_exist():
    ids = ["dgacrl/FrankaBox-v0", "dgacrl/FrankaSweep-v0", "dgacrl/StretchSocks-v0", "dgacrl/StretchKitchen-v0",
           "dgacrl/StretchMicrowave-v0", "dgacrl/StretchTable-v0", "dgacrl/StretchBasketball-v0"]
    ids += ["dgacrl/Hand" + i.split("/")[1].removeprefix("Franka").removeprefix("Stretch") for i in ids]
    assert all(i in gym.registry for i in ids)


@pytest.fixture(scope="module", params=PAIRS, ids=[f"{t}-{e}" for t, e in PAIRS])
def pair_env(request):
    task, emb = request.param
    env = make_env(task, emb)
    yield task, emb, env
    env.close()


def test_registered_id_and_torchrl_specs(pair_env):
    task, emb, env = pair_env
    name = env_id(task, emb)
    assert name in gym.registry
    genv = gym.make(name)
    assert genv.unwrapped.task.name == task and genv.unwrapped.embodiment.name == emb
    obs, info = genv.reset(seed=0)
    assert genv.observation_space.contains(obs) and set(info) == set(keys.INFO_KEYS)
    assert not info[keys.SUCCESS] and info[keys.SUBGOAL] == 0
    genv.close()
    tenv = make_torchrl_env(task=task, embodiment=emb)
    check_env_specs(tenv, seed=0)
    tenv.close()


def test_bad_input_and_clipping(pair_env):
    _, _, env = pair_env
    obs, _ = env.reset(seed=1)
    home = obs[keys.WRIST].copy()
    bad = home.copy()
    bad[0] = np.nan
    with pytest.raises(ValueError, match=r"non-finite entries at 0 \(hand0.x=nan\)"):
        env.step(bad)
    with pytest.raises(ValueError, match=r"shape \(20,\)"):
        env.step(np.zeros(7))
    degenerate = home.copy()
    degenerate[3:9] = [1, 0, 0, 2, 0, 0]
    with pytest.raises(ValueError, match="degenerate"):
        env.step(degenerate)
    far = pose_action([5.0, 0.0, 2.0])
    far[3:9] = home[3:9]
    _, _, _, _, info = env.step(far)
    assert info[keys.CLIPPED] and not info[keys.INVALID]


def test_instability_is_flagged_and_reset_recovers(pair_env):
    _, _, env = pair_env
    obs, _ = env.reset(seed=2)
    env.data.qvel[:] = 1e30
    obs, reward, terminated, truncated, info = env.step(obs[keys.WRIST])
    assert info[keys.INVALID] and terminated and reward == 0.0
    assert all(np.isfinite(v).all() for v in obs.values())
    with pytest.raises(RuntimeError, match="reset"):
        env.step(obs[keys.WRIST])
    _, info = env.reset(seed=2)
    assert not info[keys.INVALID]


def test_seeded_reset_is_reproducible(pair_env):
    _, _, env = pair_env
    a, _ = env.reset(seed=11)
    b, _ = env.reset(seed=11)
    c, _ = env.reset(seed=12)
    np.testing.assert_array_equal(a[keys.TOKENS], b[keys.TOKENS])
    assert not np.array_equal(a[keys.TOKENS], c[keys.TOKENS])


@pytest.mark.parametrize("task", [t for t in TASK_SUITE if t != "box"] + sorted(SUITE_INTERACTIONS))
def test_recorder_covers_the_task_with_the_hand(tmp_path, task):
    summary = hr.record_corpus(RecordHumanConfig(out=str(tmp_path), episodes=1, mixture=[task]), progress=False)
    assert summary["episodes"] == 1 and set(summary["per_task"]) == {task}
    assert summary["run"]["skipped_invalid"] == 0


def test_all_mixture_names_every_suite_task():
    weights = RecordHumanConfig(out="x", mixture=["all"]).mixture_weights()
    assert set(TASK_SUITE) <= set(weights)


def test_task_configs_refuse_values_that_would_silently_misbehave():
    from dgacrl.envs.tasks.kitchen import KitchenConfig
    from dgacrl.envs.tasks.microwave import MicrowaveConfig
    from dgacrl.envs.tasks.suite_interactions import CloseLidConfig
    from dgacrl.envs.tasks.table import TableConfig

    with pytest.raises(ValueError, match="the lid would fall shut by itself"):
        CloseLidConfig(start_angle=1.25)
    with pytest.raises(ValueError, match="released lid falls shut"):
        KitchenConfig(hold_angle=1.25, lid_range=1.7)
    with pytest.raises(ValueError, match="max_steps must be >= 1"):
        KitchenConfig(max_steps=0)
    with pytest.raises(ValueError, match="rest_speed > 0"):
        MicrowaveConfig(rest_speed=0.0)
    with pytest.raises(ValueError, match="place_clearance >= 0"):
        TableConfig(place_clearance=-0.01)


def test_episode_budgets_are_set_in_one_place():
    """Every registered task takes its time limit from ``EPISODE_STEPS``; ``max_steps`` in a config
    overrides it for one env and the env truncates there; every config refuses a budget below 1."""
    from dgacrl.envs.tasks.base import EPISODE_STEPS, TaskConfig

    assert set(EPISODE_STEPS) == set(TASKS)
    for task, (factory, _) in TASKS.items():
        built = factory()
        assert isinstance(built.cfg, TaskConfig) and built.cfg.max_steps is None
        assert built.max_steps == EPISODE_STEPS[task]
        with pytest.raises(ValueError, match="max_steps must be >= 1"):
            factory(max_steps=0)
    env = make_env("press_button", "stretch", task_kwargs={"max_steps": 2})
    env.reset(seed=0)
    assert env.task.max_steps == 2
    home, _ = env.embodiment.home_pose
    assert not env.step(pose_action(home))[3]
    assert env.step(pose_action(home))[3]  # truncated at the override
    env.close()
    task = TASKS["box"][0]()
    task.name = "unbudgeted"
    with pytest.raises(KeyError, match="add it to EPISODE_STEPS"):
        task.max_steps
