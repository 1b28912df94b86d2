"""Evaluate a StemVLA checkpoint in LIBERO with the standard protocol.

``python -m stemvla.recipes.evaluate <run dir or checkpoint> [key=value ...]`` (or ``stemvla-eval``;
``--help`` lists every key) runs, per task, the
fixed init states in ``cycle`` order (default 50), the suite's step limit, 10 no-op settle steps, the
chunk executor with ``replan_every`` (reported with every result), optional parallel envs
(``num_envs``), and writes ``eval/results.json``, ``eval/results.md`` (per-task and per-suite success
with 95% Wilson intervals) and ``eval/videos/*.mp4`` next to the checkpoint's run (or ``out_dir=``).
Keys are those of :class:`~stemvla.configs.train.EvalConfig` (``suite``, ``tasks``,
``num_episodes``, ``replan_every``, ``num_envs``, ``seed`` ...); defaults come from the checkpoint's
training config. ``actor.<setting>=value`` changes a sampler setting of the policy's actor for this
evaluation (``num_inference_steps``, ``eta`` for the DiT, ...; see ``get_new_version``); the
actor's settings are reported with every result. The same checkpoint and seed give the same
numbers (per-episode seeds).

The protocol, the rollouts and the tables are :mod:`stemvla.evaluation`; this is its command line.

Example:
    >>> parse_cli(["runs/default-small-dit", "num_episodes=50", "replan_every=4"])
    ('runs/default-small-dit', {'num_episodes': '50', 'replan_every': '4'})
    >>> # python -m stemvla.recipes.evaluate runs/default-small-dit num_episodes=50 replan_every=4
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from stemvla.configs import cli
from stemvla.configs.train import ConfigError, EvalConfig, check_eval_config
from stemvla.evaluation import evaluate_policy, markdown_table, with_actor_settings
from stemvla.recipes.common import RunError, run_cli
from stemvla.training import (
    configure_threads,
    load_policy,
    read_checkpoint_config,
    resolve_checkpoint,
    resolve_eval_device,
    trained_device,
)


@dataclass
class EvaluateConfig(EvalConfig):
    """The command line of ``evaluate``: the protocol (its defaults: the checkpoint's training
    config's ``eval`` section) and where and how to run it."""

    out_dir: str = ""
    """Where results.json / results.md / videos go (default: <run>/eval)."""
    threads: int = 0
    """Torch threads; 0: auto (1 when the cores are oversubscribed)."""
    actor: dict[str, Any] = field(default_factory=dict)
    """Sampler settings of the policy's actor for this evaluation: ``actor.num_inference_steps=20``,
    ``actor.eta=1.0`` (DiT) ... (see the actor's ``get_new_version``)."""


_OPTIONS = ("out_dir", "threads", "actor")


def eval_config_from(base: dict[str, Any] | None, overrides: dict[str, Any]) -> EvalConfig:
    """An :class:`EvalConfig` from a checkpoint's ``train.eval`` dict plus CLI overrides (``eval.``
    prefix optional), typed by the fields.

    Example:
        >>> eval_config_from({"suite": "libero_goal"}, {"eval.num_episodes": "5"}).num_episodes
        5
    """
    cfg = EvalConfig()
    known = {f.name for f in dataclasses.fields(EvalConfig)}
    cli.restore(cfg, {k: v for k, v in (base or {}).items() if k in known})
    cfg = cli.apply_overrides(cfg, {k.removeprefix("eval."): v for k, v in overrides.items()})
    return check_eval_config(cfg, prefix="")


ARGS = "<run dir or checkpoint> [config=FILE.json|.toml] [key=value ...] [actor.<setting>=value ...]"


def help_text() -> str:
    """``--help``: usage and every key with its type, default and meaning."""
    return cli.format_help(
        usage=cli.usage("evaluate", "stemvla-eval", ARGS),
        description=cli.description(__doc__),
        keys=cli.config_keys(EvaluateConfig()),
    ).replace("keys:", "keys (the protocol's defaults are the checkpoint's own eval settings):", 1)


def parse_cli(argv: list[str]) -> tuple[str, dict[str, Any]]:
    """``<run dir or checkpoint> key=value ...`` -> the target and its overrides, every value
    checked against its field before anything is loaded.

    Example:
        >>> parse_cli(["runs/x", "num_episodes=5", "eval.seed=1", "actor.eta=1.0"])
        ('runs/x', {'num_episodes': '5', 'seed': '1', 'actor.eta': '1.0'})
        >>> parse_cli(["runs/x", "num_episodes=five"])
        Traceback (most recent call last):
        ...
        stemvla.configs.cli.ConfigError: evaluate: num_episodes: expected an int, got 'five'
    """
    with cli.prefixed("evaluate"):
        line = cli.parse_command_line(argv, EvaluateConfig(), max_positionals=1)
        if not line.positionals:
            raise ConfigError(f"expected a run dir or checkpoint first: {ARGS} (--help lists the keys)")
        overrides = {k.removeprefix("eval."): v for k, v in line.overrides.items()}
        options = cli.apply_overrides(EvaluateConfig(), overrides)
        if options.threads < 0:
            raise ConfigError(f"threads: expected an integer >= 0, got {options.threads}")
        return line.positionals[0], overrides


def main(argv: list[str]) -> int:
    if cli.wants_help(argv):
        print(help_text())
        return 0
    target, overrides = parse_cli(argv)
    options = cli.apply_overrides(
        EvaluateConfig(), {k: v for k, v in overrides.items() if k.split(".")[0] in _OPTIONS}
    )
    configure_threads(options.threads)
    ckpt = resolve_checkpoint(target)
    saved = read_checkpoint_config(ckpt)
    with cli.prefixed("evaluate"):
        protocol = {k: v for k, v in overrides.items() if k.split(".")[0] not in _OPTIONS}
        cfg = eval_config_from((saved.get("train") or {}).get("eval"), protocol)
    device = resolve_eval_device(cfg.device, trained_device(ckpt))
    print(f"[evaluate] policy on {device} (eval.device={cfg.device})", flush=True)
    policy = with_actor_settings(load_policy(ckpt, device=device), options.actor)
    run_dir = ckpt.parent.parent if ckpt.parent.name == "checkpoints" else ckpt
    out = Path(options.out_dir) if options.out_dir else run_dir / "eval"
    try:
        summary = evaluate_policy(policy, cfg, out_dir=out, checkpoint=str(ckpt))
    except ImportError as exc:
        raise RunError(f"LIBERO is not available: {exc}") from exc
    print(markdown_table(summary))
    print(f"wrote {out / 'results.json'} and {out / 'results.md'}")
    return 0


def console_main() -> None:
    """The ``stemvla-eval`` console script."""
    run_cli(main)


if __name__ == "__main__":
    console_main()
