"""Stretch 3 stability: long random-action rollouts inside the workspace; counts invalid steps and MuJoCo warnings."""
import mujoco, numpy as np
from dgacrl.envs.embodiments.stretch import Stretch
from dgacrl.envs.manip_env import ManipulationEnv
from dgacrl.envs.tasks.box import BoxConfig, BoxTask
from dgacrl.geometry import pack_action_np, pack_hand_np

env = ManipulationEnv(BoxTask(BoxConfig(x_range=(0.2, 0.45), y_range=(-0.2, 0.2))), Stretch())
lo, hi = np.array(env.embodiment.workspace.low), np.array(env.embodiment.workspace.high)
steps = invalid = warnings = 0
for hold in (1, 10):  # a new random target every step / every 10 steps
    for seed in range(12):
        rng = np.random.default_rng(seed); env.reset(seed=seed)
        for t in range(1000):
            if t % hold == 0:
                q = rng.normal(size=4); rot = np.zeros(9); mujoco.mju_quat2Mat(rot, q / np.linalg.norm(q))
                a = pack_action_np([pack_hand_np(rng.uniform(lo, hi), rot.reshape(3, 3), rng.uniform())])
            _, _, term, trunc, info = env.step(a.astype(np.float32)); steps += 1
            invalid += bool(info["invalid"]); warnings += int(env.data.warning.number.sum())
            if term or trunc:
                env.reset(seed=seed + t)
print(f"{steps} random control steps: {invalid} invalid, {warnings} MuJoCo warnings")
