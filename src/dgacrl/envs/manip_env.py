"""``ManipulationEnv``: one gymnasium environment for every (task, embodiment) pair.

Action: the 20-D embodiment-agnostic action (``dgacrl.geometry``); the first hand slot drives the
embodiment, the second is ignored (single-arm duplication). Observation: ``WorldStateObserver``.
Reward (paper, sparse terminal): +1 on success (terminates), −1 on the last step of an episode cut by
the time limit. The time limit is the task's ``max_steps`` and is applied here, so that the −1 lands on
the right step. Bad input and simulator instability are handled as documented in ``step``.
"""

from __future__ import annotations

import copy

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces

from dgacrl import keys
from dgacrl.envs.embodiments.base import Embodiment
from dgacrl.envs.observation import TOKEN_DIM, ObservationConfig, WorldStateObserver
from dgacrl.envs.scene import HEAD_CAMERA, SceneConfig, make_scene_spec
from dgacrl.envs.tasks.base import Task
from dgacrl.geometry import ACTION_DIM, HAND_DIM, matrix_from_rot6d_np

_UNSTABLE = (mujoco.mjtWarning.mjWARN_BADQACC, mujoco.mjtWarning.mjWARN_BADQPOS,
             mujoco.mjtWarning.mjWARN_BADQVEL)
_FIELD_NAMES = [f"hand{k}.{n}" for k in range(2) for n in
                ("x", "y", "z", "r0", "r1", "r2", "r3", "r4", "r5", "closure")]


class ManipulationEnv(gym.Env):
    """A MuJoCo tabletop manipulation task driven by the 20-D wrist action.

    ``model``, ``data`` and ``n_substeps`` (physics steps per control step) are public.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, task: Task, embodiment: Embodiment, obs: ObservationConfig = ObservationConfig(),
                 n_substeps: int = 50, scene: SceneConfig = SceneConfig(), render_mode: str | None = None,
                 render_size: tuple[int, int] = (240, 320), settle_steps: int = 50):
        if n_substeps < 1:
            raise ValueError(f"n_substeps must be >= 1, got {n_substeps=}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.task, self.embodiment, self.obs_cfg = task, embodiment, obs
        self.n_substeps, self.render_mode, self.render_size = n_substeps, render_mode, render_size
        self.settle_steps = settle_steps
        spec = make_scene_spec(scene)
        embodiment.build(spec)
        task.build(spec)
        self.model = spec.compile()
        self.data = mujoco.MjData(self.model)
        embodiment.bind(self.model, self.data)
        task.bind(self.model, self.data)
        self.observer = WorldStateObserver(obs, task.props)
        self.control_dt = self.model.opt.timestep * n_substeps
        self.instruction = task.instruction
        self._renderers: dict[tuple[int, int], mujoco.Renderer] = {}
        self._t = 0
        self._needs_reset = True

        lz, lp, hp = obs.max_tokens, obs.n_points, obs.history
        obs_spaces = {
            keys.TOKENS: spaces.Box(-np.inf, np.inf, (lz, TOKEN_DIM), np.float32),
            keys.TOKEN_MASK: spaces.Box(0, 1, (lz,), bool),
            keys.POINTS: spaces.Box(-np.inf, np.inf, (lp, hp, 3), np.float32),
            keys.POINT_VISIBLE: spaces.Box(0, 1, (lp, hp), bool),
            keys.WRIST: spaces.Box(-np.inf, np.inf, (ACTION_DIM,), np.float32),
        }
        if obs.pixels:
            h, w = obs.image_size
            obs_spaces[keys.RGB] = spaces.Box(0, 255, (h, w, 3), np.uint8)
            obs_spaces[keys.DEPTH] = spaces.Box(0, np.inf, (h, w), np.float32)
        self.observation_space = spaces.Dict(obs_spaces)
        lo = np.full(ACTION_DIM, -1.0, np.float32)
        hi = np.full(ACTION_DIM, 1.0, np.float32)
        for k in range(2):
            lo[k * HAND_DIM:k * HAND_DIM + 3] = embodiment.workspace.low
            hi[k * HAND_DIM:k * HAND_DIM + 3] = embodiment.workspace.high
            lo[k * HAND_DIM + 9], hi[k * HAND_DIM + 9] = 0.0, 1.0
        self.action_space = spaces.Box(lo, hi, dtype=np.float32)

    # --- gymnasium API ---------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        mujoco.mj_resetData(self.model, self.data)
        self.embodiment.reset(self.model, self.data, self.np_random)
        self.task.reset(self.model, self.data, self.np_random)
        mujoco.mj_forward(self.model, self.data)
        pos, rot = self.embodiment.home_pose
        for _ in range(self.settle_steps):  # let objects come to rest on the table
            self.embodiment.command(self.model, self.data, pos, rot, 0.0)
            mujoco.mj_step(self.model, self.data, 1)
        self.data.warning.number[:] = 0
        self.observer.reset(self.model, self.data, self.np_random, self.embodiment)
        self._t = 0
        self._needs_reset = False
        status = self.task.evaluate(self.model, self.data, self.embodiment)
        return self._observation(), self._info(status.success, status.subgoal, False, False)

    def step(self, action):
        """Apply one 20-D action for ``n_substeps`` physics steps.

        Raises ``ValueError`` for a non-finite action (naming the entries) or a degenerate rotation.
        A wrist target outside the embodiment's workspace is clipped and ``info["clipped"]`` is True.
        If the simulator goes unstable (MuJoCo bad-QACC/QPOS/QVEL warnings or a non-finite state) the
        episode ends (``terminated``) with ``info["invalid"] = True`` and reward 0.
        """
        if self._needs_reset:
            raise RuntimeError("Call reset() before step() (the episode ended or never started).")
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (ACTION_DIM,):
            raise ValueError(f"Expected an action of shape ({ACTION_DIM},), got {a.shape}.")
        bad = np.flatnonzero(~np.isfinite(a))
        if bad.size:
            names = ", ".join(f"{i} ({_FIELD_NAMES[i]}={a[i]})" for i in bad)
            raise ValueError(f"Action has non-finite entries at {names}; check the policy output.")
        pos, clipped = self.embodiment.workspace.clip(a[0:3])
        rot = matrix_from_rot6d_np(a[3:9])
        closure = float(np.clip(a[9], 0.0, 1.0))

        before = [int(self.data.warning[w].number) for w in _UNSTABLE]
        self.embodiment.command(self.model, self.data, pos, rot, closure)
        self.embodiment.advance(self.model, self.data, self.n_substeps)
        self._t += 1
        after = [int(self.data.warning[w].number) for w in _UNSTABLE]
        invalid = after != before or not (np.all(np.isfinite(self.data.qpos))
                                          and np.all(np.isfinite(self.data.qvel)))
        if invalid:
            self._needs_reset = True
            info = self._info(False, 0, clipped, True)
            return self._observation(), 0.0, True, False, info

        self.task.after_step(self.model, self.data, self.embodiment)
        self.observer.step(self.model, self.data, self.np_random, self.embodiment)
        status = self.task.evaluate(self.model, self.data, self.embodiment)
        terminated = status.success
        truncated = not terminated and self._t >= self.task.max_steps
        reward = 1.0 if terminated else (-1.0 if truncated else 0.0)
        self._needs_reset = terminated or truncated
        return self._observation(), reward, terminated, truncated, self._info(
            status.success, status.subgoal, clipped, False)

    # --- snapshots ------------------------------------------------------------------------------------
    #: what a snapshot holds: physics (MjData), the Python state of the task (latches), embodiment (IK warm
    #: start), observer (point history), the step counter and the env's random generator
    _SNAPSHOT = ("data", "task", "embodiment", "observer", "_t", "_np_random", "_needs_reset")

    def snapshot(self) -> dict:
        """A deep copy of everything that determines the rest of the episode (``_SNAPSHOT``), sharing
        the compiled ``model``. ``restore(snapshot)`` continues exactly from here (same actions give the
        same observations bit for bit); one snapshot can be restored many times (counterfactual rollouts
        from one state, e.g. ``tools/dgac_ground_truth.py``). About 40 ms for the Franka (its IK model is
        copied too)."""
        return copy.deepcopy({name: getattr(self, name) for name in self._SNAPSHOT}, {id(self.model): self.model})

    def restore(self, snapshot: dict) -> None:
        """Return to a state taken by ``snapshot()`` of this env (the snapshot itself stays reusable)."""
        missing = [n for n in self._SNAPSHOT if n not in snapshot]
        if missing:
            raise ValueError(f"not a ManipulationEnv snapshot (missing {missing}); take it with env.snapshot().")
        if snapshot["data"].qpos.shape != self.data.qpos.shape:
            raise ValueError(f"snapshot of another model (nq {snapshot['data'].qpos.shape[0]} vs "
                             f"{self.data.qpos.shape[0]}): restore it into the env it was taken from.")
        for name, value in copy.deepcopy(snapshot, {id(self.model): self.model}).items():
            setattr(self, name, value)
        self.task.sync_model(self.model)

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        return self.render_camera(*self.render_size)

    def close(self):
        for r in self._renderers.values():
            r.close()
        self._renderers.clear()

    # --- helpers ---------------------------------------------------------------------------------
    def render_camera(self, height: int, width: int, depth: bool = False, camera: str = HEAD_CAMERA):
        """RGB ``[h, w, 3]`` uint8 (or depth ``[h, w]`` float32 in metres) from an offscreen camera.
        Shadows and reflections off, MSAA off (docs/platform.md); the Panda's collision meshes are drawn."""
        key = (height, width)
        if key not in self._renderers:
            self._renderers[key] = mujoco.Renderer(self.model, height, width)
            self._scene_option = mujoco.MjvOption()
            self._scene_option.geomgroup[:] = [1, 1, 0, 1, 0, 0]
        r = self._renderers[key]
        if depth:
            r.enable_depth_rendering()
        else:
            r.disable_depth_rendering()
        r.update_scene(self.data, camera=camera, scene_option=self._scene_option)
        r.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
        r.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
        return r.render().copy()

    def camera_matrices(self, height: int, width: int, camera: str = HEAD_CAMERA) -> tuple[np.ndarray, np.ndarray]:
        """Pinhole intrinsics ``K [3, 3]`` (pixels, for an image of ``height`` x ``width``) and the
        world-from-camera extrinsics ``[4, 4]`` (OpenCV convention: x right, y down, z forward)."""
        cam = self.model.camera(camera)
        fovy = np.deg2rad(self.model.cam_fovy[cam.id])
        f = 0.5 * height / np.tan(0.5 * fovy)
        K = np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])
        T = np.eye(4)
        # MuJoCo cameras look along -z with y up; OpenCV looks along +z with y down.
        T[:3, :3] = self.data.cam_xmat[cam.id].reshape(3, 3) @ np.diag([1.0, -1.0, -1.0])
        T[:3, 3] = self.data.cam_xpos[cam.id]
        return K, T

    def _observation(self) -> dict:
        obs = self.observer.observe(self.model, self.data, self.embodiment)
        if self.obs_cfg.pixels:
            h, w = self.obs_cfg.image_size
            obs[keys.RGB] = self.render_camera(h, w)
            obs[keys.DEPTH] = self.render_camera(h, w, depth=True).astype(np.float32)
        return obs

    def _info(self, success: bool, subgoal: int, clipped: bool, invalid: bool) -> dict:
        return {keys.SUCCESS: np.bool_(success), keys.SUBGOAL: np.int64(subgoal),
                keys.CLIPPED: np.bool_(clipped), keys.INVALID: np.bool_(invalid)}
