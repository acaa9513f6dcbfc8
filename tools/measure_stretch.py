"""Stretch 3 numbers for docs/stretch.md: reach over the contract box, Box expert success, steps/s."""
import itertools, time
import mujoco, numpy as np
from dgacrl.envs.embodiments.base import top_down_rotation
from dgacrl.envs.embodiments.franka import Franka
from dgacrl.envs.embodiments.base import front_rotation
from dgacrl.envs.embodiments.stretch import Stretch
from dgacrl.envs.manip_env import ManipulationEnv
from dgacrl.envs.tasks.base import set_free_pose
from dgacrl.envs.tasks.box import CONTAINER, OBJECT, BoxConfig, BoxTask
from dgacrl.experts.box import BoxExpert
from dgacrl.geometry import pack_action_np, pack_hand_np

cfg = BoxConfig(x_range=(0.2, 0.45), y_range=(-0.2, 0.2))
env = ManipulationEnv(BoxTask(cfg), Stretch())
m, d, emb = env.model, env.data, env.embodiment
act = lambda p, r, c=0.0: pack_action_np([pack_hand_np(np.asarray(p, float), r, c)]).astype(np.float32)
# 1) reach: from home, 12 control steps to each grid point (cube and box moved off to the far corners)
grid = list(itertools.product([0.12, 0.25, 0.38, 0.5], [-0.3, 0.0, 0.3], [0.01, 0.05, 0.2, 0.4]))
for name, rots in [("top-down yaw -pi/2,0,pi/2", [top_down_rotation(y) for y in (-np.pi / 2, 0, np.pi / 2)]),
                   ("front (+x)", [front_rotation()])]:
    ik3, ik12, phys, rot = [], [], [], []
    for p, r in itertools.product(grid, rots):
        env.reset(seed=0)
        set_free_pose(m, d, OBJECT, [0.9, 0.5, 0.03], 0); set_free_pose(m, d, CONTAINER, [0.9, -0.45, 0.001], 0)
        for t in range(12):
            env.step(act(p, r))
            if t == 2: ik3.append(emb.last_ik_error)
        ik12.append(emb.last_ik_error)
        wp, wr = emb.wrist_pose(d)
        if p[2] >= 0.05 or name.startswith("top"):  # a front grasp below 5 cm rests on the table
            phys.append(np.linalg.norm(wp - p)); rot.append(np.degrees(np.arccos(np.clip((np.trace(wr.T @ r) - 1) / 2, -1, 1))))
    print(f"{name:<26} {len(ik3)} targets: IK err after 3 steps max {1e3*max(ik3):.2f} mm, after 12 max {1e3*max(ik12):.2f} mm; "
          f"measured after 12 steps max {1e3*max(phys):.2f} mm / {max(rot):.2f} deg")
# 2) Box expert, 20 seeded episodes
for noise in (0.0, 0.5, 1.0):
    ex, ok = BoxExpert(noise=noise, seed=0, cfg=cfg), 0
    for ep in range(20):
        obs, _ = env.reset(seed=ep); ex.reset(); done = False
        while not done:
            obs, _, te, tr, info = env.step(ex.act(obs)); done = te or tr
        ok += bool(info["success"])
    print(f"Box expert on Stretch, noise {noise}: {ok}/20")
# 3) steps/s (bench_env.py's method: record the expert, replay through the env, replay ctrl through mj_step)
def bench(emb, episodes=5):
    e = ManipulationEnv(BoxTask(cfg), emb); ex = BoxExpert(noise=0.0, seed=0, cfg=cfg); rec = []
    for ep in range(episodes):
        obs, _ = e.reset(seed=ep); ex.reset(); acts, done = [], False
        while not done:
            acts.append(ex.act(obs)); obs, _, te, tr, _ = e.step(acts[-1]); done = te or tr
        rec.append(acts)
    te_, n, ctrls = 0.0, 0, []
    for ep, acts in enumerate(rec):
        e.reset(seed=ep); c = []; t = time.perf_counter()
        for a in acts:
            e.step(a); c.append(e.data.ctrl.copy())
        te_ += time.perf_counter() - t; n += len(acts); ctrls.append(c)
    tr_ = 0.0
    for ep, c in enumerate(ctrls):
        e.reset(seed=ep); t = time.perf_counter()
        for u in c:
            e.data.ctrl[:] = u; mujoco.mj_step(e.model, e.data, e.n_substeps)
        tr_ += time.perf_counter() - t
    print(f"{type(emb).__name__:<8} box: {n} steps, env {n/te_:.0f} steps/s, raw {n/tr_:.0f} steps/s "
          f"= {50*n/tr_:.0f} mj_step/s, ratio {tr_/te_:.2f}")
for _ in range(2):
    bench(Stretch()); bench(Franka())
