"""Every TensorDict / observation key of dgacrl, defined once.

Names follow the paper (Sec. "Embodiment-Agnostic Representations"): the world state is
``o_t = [z_t, P_t]`` with semantic tokens ``z_t`` and 3D point flows ``P_t``; ``s_t`` is the wrist state,
``a_t`` the action, ``I_t`` the improvement indicator, ``V_t`` the value.

No key is called ``"state"``: TorchRL's ``GymWrapper`` renames such keys (see docs/platform.md).
"""

from __future__ import annotations

# --- World state o_t = [z_t, P_t] -------------------------------------------------------------------
TOKENS = "tokens"  # z_t: [Lz, D] semantic tokens of the current frame (object tokens in sim)
TOKEN_MASK = "token_mask"  # [Lz] bool, True where a token is a real object (padding is False)
POINTS = "points"  # P_t: [Lp, H', 3] world positions of tracked points over the last H' steps
POINT_VISIBLE = "point_visible"  # [Lp, H'] bool, False where the (simulated) tracker lost the point
WRIST = "wrist_state"  # s_t: [20] two-hand wrist pose + closure, same layout as the action
RGB = "rgb"  # [h, w, 3] uint8 head-camera image (optional)
DEPTH = "depth"  # [h, w] float32 head-camera depth in metres (optional)

# --- Action and auxiliary inputs m_t ---------------------------------------------------------------
ACTION = "action"  # a_t: [20] (or an action chunk [H, 20] in datasets)
INSTRUCTION = "instruction"  # language instruction (str, non-tensor)
TASK_ID = "task_id"  # integer id of the task / instruction template
INDICATOR = "indicator"  # I_t in {0, 1}; 2 means "null" (unconditional, CFG dropout)

# --- Environment bookkeeping (TorchRL conventions) -------------------------------------------------
NEXT = "next"
REWARD = "reward"
DONE = "done"
TERMINATED = "terminated"
TRUNCATED = "truncated"
SUCCESS = "success"  # bool, task success criterion met (checked from simulator state)
SUBGOAL = "subgoal"  # int, index of the current subgoal of the task
INVALID = "invalid"  # bool, the simulator went unstable; the episode was ended
CLIPPED = "clipped"  # bool, the commanded wrist target was clipped to the workspace

IS_INIT = "is_init"  # bool [1], True on the first step of an episode (TorchRL's InitTracker)
EPISODE_SEED = "episode_seed"  # int64, the env seed the episode was reset from (-1: a spare episode)
POLICY_STEP = "policy_step"  # int64, the deployed policy's step in the episode (eval/policy_module.py)

INFO_KEYS = (SUCCESS, SUBGOAL, INVALID, CLIPPED)
OBSERVATION_KEYS = (TOKENS, TOKEN_MASK, POINTS, POINT_VISIBLE, WRIST)
PIXEL_KEYS = (RGB, DEPTH)

# --- On-disk episodes (docs/data_format.md): per-frame tracks, from which P_t windows are cut ---------
TRACKS = "point_tracks"  # [T, Lp, 3] world positions of the tracked points at every frame
TRACK_VISIBLE = "track_visible"  # [T, Lp] bool
CAM_EXTRINSICS = "cam_extrinsics"  # [T, 4, 4] world-from-camera transform of the head camera

# --- Training windows cut from episodes (data/windows.py): batch [B] -------------------------------
HIST_TOKENS = "hist_tokens"  # z_{t-H'+1:t}: [B, H', Lz, D]
HIST_TOKEN_MASK = "hist_token_mask"  # [B, H', Lz]
HIST_WRIST = "hist_wrist"  # s_{t-H'+1:t}: [B, H', 20]
ACTION_CHUNK = "action_chunk"  # a_{t:t+H-1}: [B, H, 20] (padded past the episode end by the last action)
ACTION_MASK = "action_mask"  # [B, H] bool, False on padding
FUTURE_TOKENS = "future_tokens"  # z_{t+H-1}: [B, Lz, D]
FUTURE_POINTS = "future_points"  # P_{t+H-1}: [B, Lp, H', 3]
LANG = "lang"  # language / instruction embedding [B, D_lang]
INSTRUCTION_ID = "instruction_id"  # [B] int index into the instruction vocabulary

# --- Episode / learning quantities -----------------------------------------------------------------
EPISODE = "episode"  # int episode id (trajectory key for slice samplers)
STEP = "step_count"  # int control step within the episode
VALUE = "value"  # V_t
VALUE_TARGET = "value_target"  # gamma^(T-t) r_T
ADVANTAGE = "advantage"  # A_hat (Eq. advantage)

# --- Model internals (models/policy.py): the encoded policy context h_t, exchanged with DGAC ----------
CONTEXT = "context"  # [B, Lc, W] conditioning tokens of the policy encoder (h_t of Eq. comp_fm, encoded)
CONTEXT_MASK = "context_mask"  # [B, Lc] bool, True where a conditioning token is real
CONTEXT_COND = "context_cond"  # [B, W] the indicator's flow-time embedding (policy.indicator_in_time)

# --- Self-improvement (DGAC, advantage-conditioned update) -----------------------------------------
REPAIRED = "repaired"  # [B] bool, DGAC relabeled the action chunk of this failed window
RECOVERABLE = "recoverable"  # [B] bool, passed the delta_v / delta_s recoverability test
RETRIEVED_INDEX = "retrieved_index"  # [B] long, index of the reference state o~_t in D_succ (-1 if none)
SIMILARITY = "similarity"  # [B] sim(o_t, o~_t)
VALUE_GAP = "value_gap"  # [B] |V(o~_t) - V(o_t)|
PRED_VALUE = "pred_value"  # [B] V(o^_{t+H-1}) of the selected candidate
VALUE_GAIN = "value_gain"  # [B] predicted value gain V(o^*_{t+H-1}) - V(o_t)
ORIGINAL_ACTION = "original_action_chunk"  # [B, H, 20] the action chunk before relabeling
SAMPLE_WEIGHT = "sample_weight"  # [B] per-sample loss weight (AWR)
SPLIT = "split"  # [B] int: 0 success, 1 fail, 2 repair (experience store)
