"""LIBERO evaluation of a policy with the standard protocol, as library blocks.

``protocol`` (which suite, instruction and init states a task runs), ``inference`` (the policy as
rollouts call it), ``rollout`` (one task's episodes, simulator faults included), ``summary``
(``results.json`` and its markdown table), ``stats`` (Wilson intervals) and ``runner`` (every task
of a config). ``python -m stemvla.recipes.evaluate`` is the command line over them.

Example:
    >>> from stemvla.evaluation import wilson_interval
    >>> round(wilson_interval(40, 50)[0], 4)
    0.6696
"""

from stemvla.evaluation.inference import (
    InferencePolicy,
    actor_settings,
    policy_variant,
    still_history,
    with_actor_settings,
)
from stemvla.evaluation.protocol import (
    INSTRUCTION_MODES,
    PERTURBATIONS,
    TaskProtocol,
    check_protocol,
    check_suite_tasks,
    max_steps_for,
    task_protocol,
)
from stemvla.evaluation.rollout import (
    MAX_FAULTS_IN_A_ROW,
    EpisodeResult,
    SimulatorFault,
    rollout_task,
    run_episodes,
)
from stemvla.evaluation.runner import evaluate_policy
from stemvla.evaluation.stats import mcnemar_exact, paired_test, wilson_interval
from stemvla.evaluation.summary import markdown_table, summarize

__all__ = [
    "INSTRUCTION_MODES",
    "MAX_FAULTS_IN_A_ROW",
    "PERTURBATIONS",
    "EpisodeResult",
    "InferencePolicy",
    "SimulatorFault",
    "TaskProtocol",
    "actor_settings",
    "check_protocol",
    "check_suite_tasks",
    "evaluate_policy",
    "markdown_table",
    "mcnemar_exact",
    "max_steps_for",
    "paired_test",
    "policy_variant",
    "rollout_task",
    "run_episodes",
    "still_history",
    "summarize",
    "task_protocol",
    "wilson_interval",
    "with_actor_settings",
]
