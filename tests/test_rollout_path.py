"""The one rollout path: the deployed policy as a TensorDict module, collected by TorchRL collectors on one or two
workers, replays every seed exactly as the step-by-step loop it replaced (success, length, actions); the
episodes it records are the on-disk format; bad input says what to set."""

import numpy as np
import pytest
import torch
from torchrl.envs import GymWrapper

from dgacrl import keys
from dgacrl.cores import core_budget
from dgacrl.data.episode import episode_from_steps, validate_tensordict
from dgacrl.eval.collect import RolloutEnv, collect_episodes
from dgacrl.eval.policy_actor import PolicyActor
from dgacrl.eval.policy_module import StepActorModule, check_policy_env, make_policy_module
from dgacrl.experts import make_expert
from dgacrl.improve.rollouts import record
from tests.test_improve import pretrained  # noqa: F401  (the module's tiny pretrained bundle)

MAX_STEPS = 24
SEEDS = [1_000_000, 1_000_001, 1_000_002]


@pytest.fixture(scope="module")
def deployed(pretrained):  # noqa: F811
    """``(models, info, RolloutEnv, instruction id)`` of the tiny bundle on Box/Franka, short episodes."""
    from dgacrl.train.bundle import load_bundle

    models, info = load_bundle(pretrained)
    env = RolloutEnv("box", "franka", {"history": info["window"].history, "n_points": info["config"].shapes.n_points},
                     {"max_steps": MAX_STEPS})
    gym_env = env.gym()
    iid = info["vocab"].id(gym_env.unwrapped.instruction)
    gym_env.close()
    return models, info, env, iid


def reference_loop(env, actor, seed: int) -> dict | None:
    """The loop the collectors replaced (improve/rollouts.record over experts/human_recorder.rollout): reset from
    ``seed``, ``actor.act(obs)`` until done; None if the episode went invalid."""
    obs, _ = env.reset(seed=seed)
    actor.reset(seed) if isinstance(actor, PolicyActor) else actor.reset()
    frames, actions, rewards = [obs], [], [0.0]
    while True:
        action = actor.act(obs)
        obs, reward, terminated, truncated, info = env.step(action)
        if info[keys.INVALID]:
            return None
        frames.append(obs)
        actions.append(np.asarray(action, dtype=np.float32))
        rewards.append(float(reward))
        if terminated or truncated:
            break
    return {"frames": frames, "actions": actions + actions[-1:], "rewards": rewards,
            "success": bool(info[keys.SUCCESS]), "steps": len(actions)}


@pytest.mark.parametrize("guidance,execute", [(1.0, None), (1.5, 2)])
def test_env_rollout_with_the_module_plays_the_step_actor(deployed, guidance, execute):
    models, info, env, iid = deployed
    policy = make_policy_module(models["policy"], info["window"], iid, execute=execute, indicator=1, guidance=guidance)
    tenv = env.torchrl(seeds=SEEDS[:1])
    check_policy_env(policy, tenv)
    td = tenv.rollout(MAX_STEPS + 5, policy)
    ref = reference_loop(env.gym(), PolicyActor(models["policy"], info["window"], iid, execute=execute, indicator=1,
                                                guidance=guidance), SEEDS[0])
    assert td.batch_size[0] == ref["steps"] == MAX_STEPS
    torch.testing.assert_close(td[keys.ACTION], torch.as_tensor(np.stack(ref["actions"][:-1])), rtol=0, atol=0)
    assert td[keys.HIST_TOKENS].shape[1:] == (info["window"].history, *td[keys.TOKENS].shape[1:])
    assert td[keys.POLICY_STEP].tolist() == list(range(MAX_STEPS))


@pytest.mark.parametrize("workers", [1, 2])
def test_collected_episodes_replay_the_loop_per_seed(deployed, workers, monkeypatch):
    monkeypatch.setenv("DGACRL_CORES", "2")
    models, info, env, iid = deployed
    policy = make_policy_module(models["policy"], info["window"], iid, indicator=1, guidance=1.5)
    got = collect_episodes(env, policy, SEEDS, workers=workers)
    gym_env = env.gym()
    actor = PolicyActor(models["policy"], info["window"], iid, indicator=1, guidance=1.5)
    for ep, seed in zip(got, SEEDS, strict=True):
        ref = reference_loop(gym_env, actor, seed)
        assert ep.seed == seed and not ep.invalid and ref is not None
        assert (ep.success, ep.steps) == (ref["success"], ref["steps"])
        torch.testing.assert_close(ep.frames[keys.ACTION], torch.as_tensor(np.stack(ref["actions"])), rtol=0, atol=0)


def test_record_writes_the_episode_format_of_the_loop(deployed):
    models, info, env, iid = deployed
    policy = make_policy_module(models["policy"], info["window"], iid, indicator=1)
    episodes, stats = record(env, policy, SEEDS[:2], "rollout_iter1", workers=1, extra_meta={"iteration": 1})
    assert stats.episodes == 2 and len(episodes) == 2 - stats.invalid and stats.steps == [MAX_STEPS] * len(episodes)
    gym_env = env.gym()
    K, T_cam = gym_env.unwrapped.camera_matrices(120, 160)
    actor = PolicyActor(models["policy"], info["window"], iid, indicator=1)
    for (td, meta), seed in zip(episodes, SEEDS):
        validate_tensordict(td, meta)
        assert meta["seed"] == seed and meta["source"] == "rollout_iter1" and meta["iteration"] == 1
        assert meta["length"] == MAX_STEPS + 1 and meta["task"] == "box" and meta["embodiment"] == "franka"
        ref = reference_loop(gym_env, actor, seed)
        want = episode_from_steps(ref["frames"], ref["actions"], ref["rewards"], T_cam)
        assert set(td.keys()) == set(want.keys())
        for k in want.keys():
            assert torch.equal(td[k], want[k]), k


def test_expert_demos_continue_the_experts_generator():
    """A scripted expert runs in this process and carries its generator across episodes, as before."""
    env = RolloutEnv("box", "franka", task_kwargs={"max_steps": 60})
    gym_env = env.gym()
    demo = make_expert(gym_env, noise=0.5, seed=3)
    module = StepActorModule(demo.act, demo.reset)
    first, _ = record(env, module, [7, 8], "demo", workers=1)
    second, _ = record(env, module, [9], "demo", workers=1)
    expert = make_expert(gym_env, noise=0.5, seed=3)
    for (td, meta), seed in zip(first + second, [7, 8, 9]):
        ref = reference_loop(gym_env, expert, seed)
        assert meta["seed"] == seed and meta["success"] == ref["success"]
        assert torch.equal(td[keys.ACTION], torch.as_tensor(np.stack(ref["actions"])))


def test_bad_input_says_what_to_set(deployed, monkeypatch):
    models, info, env, iid = deployed
    policy = make_policy_module(models["policy"], info["window"], iid)
    from dgacrl.envs import make_env

    plain = GymWrapper(make_env("box", "franka", obs=env.obs))
    with pytest.raises(ValueError, match="InitTracker"):
        check_policy_env(policy, plain)
    other = RolloutEnv("box", "franka", {"history": info["window"].history + 1, "n_points": env.obs["n_points"]})
    with pytest.raises(ValueError, match="obs=\\{'history'"):
        check_policy_env(policy, other.torchrl())
    monkeypatch.setenv("DGACRL_CORES", "2")
    with pytest.raises(ValueError, match="set workers <= 2"):
        core_budget(workers=3)
    with pytest.raises(ValueError, match="threads <= 1"):
        core_budget(workers=2, threads=2)
    assert core_budget(tasks=1).workers == 1 and core_budget().workers == 2
    with pytest.raises(ValueError, match="distinct"):
        collect_episodes(env, policy, [1, 1])
    with pytest.raises(ValueError, match="execute must be in"):
        make_policy_module(models["policy"], info["window"], iid, execute=info["window"].chunk + 1)


def test_human_recorder_rollout_replays_the_loop_with_rgb():
    """The floating hand's episode (experts/human_recorder.rollout) collected through TorchRL equals the gymnasium
    loop it replaced, camera frames included."""
    from dgacrl.config import HumanVariabilityConfig, RecordHumanConfig
    from dgacrl.envs import make_env
    from dgacrl.experts import human_recorder as hr

    spec = hr.sample_spec(np.random.default_rng([0, 2, 0]), RecordHumanConfig(out="x").mixture_weights(),
                          HumanVariabilityConfig())
    env = make_env(spec.task, hr.EMBODIMENT, task_kwargs=spec.task_kwargs)
    ep = hr.rollout(env, hr.make_human_expert(env, spec), spec.seed, rgb_size=(24, 32))
    expert = hr.make_human_expert(env, spec)
    obs, _ = env.reset(seed=spec.seed)
    frames, actions = [env.render_camera(24, 32)], []
    while True:
        actions.append(expert.act(obs))
        obs, _, terminated, truncated, _ = env.step(actions[-1])
        frames.append(env.render_camera(24, 32))
        if terminated or truncated:
            break
    assert ep.steps == len(actions)
    assert torch.equal(ep.frames[keys.ACTION][:-1], torch.as_tensor(np.stack(actions), dtype=torch.float32))
    assert torch.equal(ep.frames[keys.RGB], torch.as_tensor(np.stack(frames)))
