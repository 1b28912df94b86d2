"""On-policy RL fine-tuning of a StemVLA policy, as library blocks that
:mod:`stemvla.recipes.online_finetune` puts together (docs/rl.md).

``toy`` (the toy task's model overrides, demos, BC), ``policy`` (the policy to fine-tune), ``envs`` (one
step = one chunk decision), ``collector`` (seeded, fault-tolerant batches), ``update`` (the PPO epochs),
``evaluation`` (greedy held-out success), ``metrics`` (logs and curves), ``checkpoint`` (save and
resume) and ``checks`` (config checks before a run).

Example:
    >>> from stemvla.configs.rl import rl_config
    >>> from stemvla.rl import make_env_factory
    >>> make_env_factory(rl_config("quick"), batch=2)().batch_size
    torch.Size([2])
"""

from stemvla.rl.checkpoint import (
    RL_STATE_FILE,
    Learner,
    resolve_run_dir,
    restore_checkpoint,
    save_rl_checkpoint,
)
from stemvla.rl.checks import check_rl_config
from stemvla.rl.collector import CollectionFault, SeededCollection, iteration_seed, make_collector
from stemvla.rl.envs import (
    DECISION_COUNT,
    ENV_STEPS,
    decision_transforms,
    inner_step_counter,
    libero_init_ids,
    make_env_factory,
)
from stemvla.rl.evaluation import check_libero_episodes, evaluate, first_episode_success
from stemvla.rl.metrics import RunMetrics, plot_metrics, rollout_stats
from stemvla.rl.policy import build_policy, configure_actor, executed_prefix, policy_model_config
from stemvla.rl.toy import toy_behaviour_cloning, toy_demos, toy_model_overrides
from stemvla.rl.update import ppo_update

__all__ = [
    "DECISION_COUNT",
    "ENV_STEPS",
    "RL_STATE_FILE",
    "CollectionFault",
    "Learner",
    "RunMetrics",
    "SeededCollection",
    "build_policy",
    "check_libero_episodes",
    "check_rl_config",
    "configure_actor",
    "decision_transforms",
    "evaluate",
    "executed_prefix",
    "first_episode_success",
    "inner_step_counter",
    "iteration_seed",
    "libero_init_ids",
    "make_collector",
    "make_env_factory",
    "plot_metrics",
    "policy_model_config",
    "ppo_update",
    "resolve_run_dir",
    "restore_checkpoint",
    "rollout_stats",
    "save_rl_checkpoint",
    "toy_behaviour_cloning",
    "toy_demos",
    "toy_model_overrides",
]
