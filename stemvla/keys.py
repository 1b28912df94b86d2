"""Every tensordict key StemVLA reads or writes, spelled once.

Keys that torchrl's VLA schema already names take its values (``torchrl.data.vla``'s ``*_KEY``
constants; ``tests/test_layering.py`` checks that they stay equal). They are written out here rather
than imported because importing ``torchrl.data`` loads ``torchrl.envs`` and, with it, MuJoCo, and this
module sits below the blocks (:mod:`stemvla.modules`), which need neither. The keys StemVLA adds are
defined here too. Import keys from this module, never spell them inline.

Example:
    >>> from stemvla import keys
    >>> keys.ACTION_CHUNK
    ('vla_action', 'chunk')
"""

from __future__ import annotations

# --- torchrl's VLA schema (torchrl.data.vla: ACTION_CHUNK_KEY, ..., VLA_ACTION_KEY) --------------
ACTION_CHUNK = ("vla_action", "chunk")  # float [n, A]
ACTION_IS_PAD = "action_is_pad"  # bool [n], True past the episode end
ACTION = "action"  # float [A], what the env executes
IMAGE = ("observation", "image")  # uint8 [3,H,W]
INSTRUCTION = "language_instruction"  # str (NonTensor)
STATE = ("observation", "state")  # float [8]
VLA_ACTION = "vla_action"

# --- observations (env / dataset) -------------------------------------------------------------
WRIST_IMAGE = ("observation", "wrist_image")  # uint8 [3,H,W]

# --- history (frame-history transform / sampler) ----------------------------------------------
HISTORY_IMAGE = ("history", "image")  # uint8 [T,3,H,W]
HISTORY_GEOMETRY = ("history", "geometry")  # float [T,P,Cg]: cached per-frame VGGT features
HISTORY_MASK = ("history", "mask")  # bool [T]: True where the frame is real (not start padding)

# --- tokens (encoders) -------------------------------------------------------------------------
TOKENS_HISTORY = ("tokens", "history")  # float [T*q, D]
TOKENS_TEXT = ("tokens", "text")  # float [N_text, D]
TOKENS_STATE = ("tokens", "state")  # float [1, D]
TOKENS_IMAGE = ("tokens", "image")  # float [N_img, D] (agentview + wrist)
TEXT_EMBEDDING = ("text", "embedding")  # float [E]: cached frozen text-encoder output

# --- latents (backbone) -------------------------------------------------------------------------
LATENT_GEOMETRY = ("latent", "geometry")  # float [9, D]
LATENT_ACTION = ("latent", "action")  # float [q_a, D]

# --- training heads ----------------------------------------------------------------------------
PRED_FUTURE_GEOMETRY = ("prediction", "future_geometry")
PRED_FUTURE_IMAGE = ("prediction", "future_image")
TARGET_FUTURE_GEOMETRY = ("target", "future_geometry")
TARGET_FUTURE_IMAGE = ("target", "future_image")

# --- actor extras (on-policy RL) ---------------------------------------------------------------
ACTION_CHAIN = ("vla_action", "chain")  # float [K+1, n, A]: the sampled denoising chain x_K..x_0
ACTION_CHAIN_LOG_PROB = (
    "vla_action",
    "chain_log_prob",
)  # float [K, n]: per-step, per-chunk-step Gaussian log-prob
ACTION_NOISE = ("vla_action", "noise")  # float [n, A]: the initial noise x_K (for replay)
EXEC_MASK = ("vla_action", "executed")  # optional bool [..., n]: True where the chunk step was executed
ADVANTAGE = "advantage"  # float [1]: GAE or group-normalised advantage of a decision
VALUE_TARGET = "value_target"  # float [1]: the critic's regression target
VALUE = "state_value"  # float [1]: the critic's V(s) (torchrl's default value key)
ENV_STEPS = "env_steps"  # int64 [1]: inner simulator steps; next - current = actions a decision ran
DECISION_COUNT = "decision_count"  # int64 [1]: chunk decisions since reset (the RL episode limit)

# --- bookkeeping ---------------------------------------------------------------------------------
SUCCESS = "success"
GOALS_MET = "goals_met"  # int64 [1]: the task's BDDL goal predicates that hold now (success: all)
EPISODE = ("collector", "traj_ids")
TASK_ID = "task_id"
FRAME_INDEX = "frame_index"  # int64: index of a frame within its episode (dataset frames)
DONE = ("next", "done")  # bool [1]: True on the last frame of an episode (torchrl convention)
STEP_COUNT = "step_count"  # int64 [1]: env steps since reset (torchrl StepCounter's default key)
IS_INIT = "is_init"  # bool [1]: first step of an episode (torchrl InitTracker's default key)
# uint8 [S, 2S, 3]: agentview | wrist at the recorder's size, only in envs built with record_size > 0
VIDEO_FRAME = ("video", "frame")

TORCHRL_SCHEMA = {  # our name -> torchrl.data.vla's constant of the same key
    "ACTION_CHUNK": "ACTION_CHUNK_KEY",
    "ACTION_IS_PAD": "ACTION_IS_PAD_KEY",
    "ACTION": "ACTION_KEY",
    "IMAGE": "IMAGE_KEY",
    "INSTRUCTION": "INSTRUCTION_KEY",
    "STATE": "STATE_KEY",
    "VLA_ACTION": "VLA_ACTION_KEY",
}

__all__ = [name for name in dir() if name.isupper()]
