"""Every TensorDict / observation key of dgacrl, defined once.

Names follow the paper (Sec. "Embodiment-Agnostic Representations"): the world state is
``o_t = [z_t, P_t]`` with semantic tokens ``z_t`` and 3D point flows ``P_t``; ``s_t`` is the wrist state,
``a_t`` the action, ``I_t`` the improvement indicator, ``V_t`` the value.

No key is called ``"state"``: TorchRL's ``GymWrapper`` renames such keys (see FACTS.md).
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

INFO_KEYS = (SUCCESS, SUBGOAL, INVALID, CLIPPED)
OBSERVATION_KEYS = (TOKENS, TOKEN_MASK, POINTS, POINT_VISIBLE, WRIST)
PIXEL_KEYS = (RGB, DEPTH)

# --- Episode / learning quantities -----------------------------------------------------------------
EPISODE = "episode"  # int episode id (trajectory key for slice samplers)
STEP = "step_count"  # int control step within the episode
VALUE = "value"  # V_t
VALUE_TARGET = "value_target"  # gamma^(T-t) r_T
ADVANTAGE = "advantage"  # A_hat (Eq. advantage)
