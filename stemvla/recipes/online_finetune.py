"""On-policy RL fine-tuning (DPPO-style PPO over the denoising chain) of a StemVLA policy.

``python -m stemvla.recipes.online_finetune [preset] [key=value ...]`` with presets ``quick`` (toy,
< 5 min on CPU), ``toy`` (the learnability setting) and ``libero``; keys are dotted fields of
:class:`stemvla.configs.rl.RLConfig` (``model.init_from=runs/offline_bc/x env.num_workers=2``).

Loop, per iteration: the torchrl ``Collector`` (``direct``, ``process`` or ``ray`` backend) gathers
``workers x envs x max_decisions`` chunk decisions with the stochastic RL sampler
(:class:`~stemvla.objectives.rl.ChainActor`, one outer env step = one chunk via ``MultiAction``,
sparse success reward via ``SuccessReward``); latents and critic values are computed once
(:func:`~stemvla.objectives.rl.add_values`), then GAE over decisions (or GRPO group advantages),
``epochs`` passes of :class:`~stemvla.objectives.rl.DenoisingPPOLoss` (critic only for the first
``critic_warmup`` iterations), and the new weights are pushed to the collector workers. Greedy
success is measured on held-out init states (LIBERO: the first ``eval_init_states`` of the task's
list, never used for training; toy: a disjoint seed stream) before, during and after training.

Example:
    >>> from stemvla.configs.rl import rl_config
    >>> from stemvla.recipes.online_finetune import build_policy
    >>> policy = build_policy(rl_config("quick"))  # doctest: +SKIP
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.envs import Compose, StepCounter, SuccessReward, ToyVLAEnv, TransformedEnv
from torchrl.envs.transforms import MultiAction
from torchrl.objectives.value import GAE

from stemvla import keys, make_stemvla
from stemvla.configs.rl import RLConfig, rl_config
from stemvla.modules.actors import DiTActor, FlowMatchingActor
from stemvla.modules.critic import ValueHead
from stemvla.objectives.rl import ChainActor, DenoisingPPOLoss, add_values, group_advantage

__all__ = [
    "build_policy",
    "evaluate",
    "first_episode_success",
    "main",
    "make_env_factory",
    "toy_model_overrides",
    "train",
    "wilson_interval",
]


# --------------------------------------------------------------------------------------------------
# policy
# --------------------------------------------------------------------------------------------------
def toy_model_overrides(action_dim: int) -> dict[str, Any]:
    """:func:`make_stemvla` overrides that make a policy read ``ToyVLAEnv``'s keys.

    The toy env writes ``("observation","image")`` uint8 ``[3,16,16]`` (the image encoder resizes it
    to its input size), ``("observation","state")`` ``[2 A]`` (last action, target) and the
    instruction; it has no wrist camera and no history, so those are switched off.

    Example:
        >>> toy_model_overrides(2)["state_dim"]
        4
    """
    return {
        "action_dim": action_dim,
        "state_dim": 2 * action_dim,
        "use_history": False,
        "use_fsgwp": False,
        "use_pixel_head": False,
        "image.use_wrist": False,
    }


def _configure_actor(actor: nn.Module, cfg: RLConfig) -> None:
    m = cfg.model
    actor.min_std = float(m.min_std)
    actor.noise_clip = m.noise_clip
    if isinstance(actor, DiTActor):
        actor.rl_eta = m.rl_eta
    elif isinstance(actor, FlowMatchingActor):
        actor.noise_method = m.flow_noise_method
        actor.noise_std = float(m.flow_noise_std)
        actor.noise_level = float(m.flow_noise_level)
    actor._validate()


def build_policy(cfg: RLConfig) -> nn.Module:
    """The policy to fine-tune: from ``model.init_from`` (an offline_bc run) or fresh (with a warning)."""
    m = cfg.model
    if m.init_from:
        policy = _load_offline_bc(m.init_from)
    else:
        warnings.warn(
            f"online_finetune: model.init_from is not set, fine-tuning a fresh {m.preset!r} StemVLA "
            "(DPPO is meant to fine-tune a behaviour-cloned policy)",
            stacklevel=2,
        )
        overrides = dict(m.overrides)
        if cfg.env.kind == "toy":
            overrides = {**toy_model_overrides(cfg.env.toy_action_dim), **overrides}
        policy = make_stemvla(m.preset, actor=m.actor, **overrides)
        if cfg.env.kind == "toy" and m.toy_bc_steps:
            toy_behaviour_cloning(policy, cfg, steps=m.toy_bc_steps)
    _configure_actor(policy.actor, cfg)
    return policy


def toy_demos(cfg: RLConfig, batch: int, generator: torch.Generator) -> TensorDictBase:
    """Demonstrations for ``ToyVLAEnv`` (tracking mode): the chunk repeats the target, shifted by
    ``model.toy_demo_bias`` (a suboptimal demonstrator, so BC alone stays imperfect).

    Example:
        >>> td = toy_demos(rl_config("quick"), 3, torch.Generator().manual_seed(0))
        >>> bool((td["vla_action", "chunk"][:, 0] == td["observation", "state"][:, 2:]).all())
        True
    """
    from tensordict import NonTensorStack, TensorDict

    a = cfg.env.toy_action_dim
    n = model_chunk_size(cfg)
    target = torch.rand(batch, a, generator=generator) - 0.5
    last = torch.where(
        torch.rand(batch, 1, generator=generator) < 0.5,
        torch.zeros(batch, a),
        target + 0.3 * torch.randn(batch, a, generator=generator),
    )
    image = torch.randint(0, 256, (batch, 3, 16, 16), generator=generator, dtype=torch.uint8)
    return TensorDict(
        {
            keys.IMAGE: image,
            keys.STATE: torch.cat([last, target], -1),
            keys.INSTRUCTION: NonTensorStack(*[_TOY_INSTRUCTION] * batch),
            keys.ACTION_CHUNK: (target + cfg.model.toy_demo_bias)[:, None, :].expand(batch, n, a).clone(),
        },
        batch_size=[batch],
    )


_TOY_INSTRUCTION = "push the T-shaped block onto the target"


def model_chunk_size(cfg: RLConfig) -> int:
    from stemvla.configs.model import model_config

    return model_config(cfg.model.preset, **cfg.model.overrides).chunk_size


def toy_behaviour_cloning(policy: nn.Module, cfg: RLConfig, *, steps: int, batch: int = 64) -> list[float]:
    """A short BC stand-in for offline_bc on the toy env: ``steps`` Adam steps on oracle demos.

    Few steps leave an imperfect policy (the fine-tuning starting point DPPO is designed for).
    """
    from stemvla.objectives.stemvla_loss import StemVLALoss

    gen = torch.Generator().manual_seed(cfg.run.seed + 123)
    loss_fn = StemVLALoss(policy)
    opt = torch.optim.AdamW([p for p in policy.parameters() if p.requires_grad], lr=cfg.model.toy_bc_lr)
    losses = []
    policy.train()
    for _ in range(int(steps)):
        out = loss_fn(toy_demos(cfg, batch, gen))
        opt.zero_grad(set_to_none=True)
        out["loss_action"].backward()
        opt.step()
        losses.append(float(out["loss_action"].detach()))
    return losses


def _load_offline_bc(path: str) -> nn.Module:
    try:
        from stemvla.recipes import common
    except ImportError as err:  # pragma: no cover - depends on the offline_bc recipe
        raise ImportError("model.init_from needs stemvla.recipes.common (the offline_bc recipe)") from err
    loader = getattr(common, "load_policy", None)
    if loader is None:  # pragma: no cover
        raise ImportError("stemvla.recipes.common has no load_policy(path)")
    return loader(path)


# --------------------------------------------------------------------------------------------------
# environments
# --------------------------------------------------------------------------------------------------
def _toy_env(cfg: RLConfig, *, seed: int, batch: int) -> TransformedEnv:
    e = cfg.env
    base = ToyVLAEnv(
        action_dim=e.toy_action_dim,
        state_dim=2 * e.toy_action_dim,
        success_steps=e.toy_success_steps,
        success_tol=e.toy_success_tol,
        batch_size=[batch],
        seed=seed,
    )
    return TransformedEnv(
        base,
        Compose(
            MultiAction.from_vla(stack_rewards=False), SuccessReward(), StepCounter(max_steps=e.max_decisions)
        ),
    )


def _libero_init_split(cfg: RLConfig, split: str) -> Any:
    from libero.libero import benchmark

    states = benchmark.get_benchmark_dict()[cfg.env.task_suite]().get_task_init_states(cfg.env.task_id)
    k = cfg.env.eval_init_states
    if not 0 < k < len(states):
        raise ValueError(f"env.eval_init_states must be in [1, {len(states) - 1}], got {k}")
    return states[:k] if split == "eval" else states[k:]


def _libero_env(cfg: RLConfig, *, split: str, worker: int) -> TransformedEnv:
    from stemvla.envs import libero as libero_envs

    e = cfg.env
    env = libero_envs.make_libero_env(
        e.task_suite,
        e.task_id,
        init_states=_libero_init_split(cfg, split),
        init_state_mode="cycle" if split == "eval" else "random",
        camera_size=e.camera_size,
        max_episode_steps=e.max_env_steps,
        seed=cfg.run.seed * 1000 + worker + (10**6 if split == "eval" else 0),
    )
    from stemvla.envs.chunking import macro_step

    return TransformedEnv(env, Compose(macro_step(), SuccessReward(), StepCounter(max_steps=e.max_decisions)))


def make_env_factory(
    cfg: RLConfig, *, split: str = "train", worker: int = 0, batch: int | None = None
) -> Callable:
    """A picklable zero-argument env constructor (for collector workers).

    ``split="train"`` and ``"eval"`` never share init states: LIBERO splits the task's init-state list,
    the toy env uses disjoint seed streams (its targets are continuous draws).

    Example:
        >>> env = make_env_factory(rl_config("quick"), batch=2)()
        >>> env.reset()["observation", "state"].shape
        torch.Size([2, 4])
    """
    if cfg.env.kind == "toy":
        seed = cfg.run.seed * 1000 + worker + (10**6 if split == "eval" else 0)
        n = cfg.env.toy_envs if batch is None else batch
        return _Factory(_toy_env, cfg, seed=seed, batch=n)
    if cfg.env.kind == "libero":
        return _Factory(_libero_env, cfg, split=split, worker=worker)
    raise ValueError(f"env.kind must be 'toy' or 'libero', got {cfg.env.kind!r}")


class _Factory:
    """``functools.partial`` with a readable repr (pickled into worker processes)."""

    def __init__(self, fn: Callable, cfg: RLConfig, **kwargs: Any) -> None:
        self.fn, self.cfg, self.kwargs = fn, cfg, kwargs

    def __call__(self) -> TransformedEnv:
        return self.fn(self.cfg, **self.kwargs)


def make_collector(cfg: RLConfig, policy: nn.Module) -> Any:
    """torchrl ``Collector`` over ``env.num_workers`` workers with the configured backend."""
    from torchrl.collectors import Collector

    e = cfg.env
    per_worker = (e.toy_envs if e.kind == "toy" else 1) * e.max_decisions
    frames = per_worker * e.num_workers
    common_kw: dict[str, Any] = dict(frames_per_batch=frames, total_frames=-1)
    if e.backend == "direct":
        if e.num_workers != 1:
            raise ValueError("env.backend='direct' runs one worker; use 'process' for env.num_workers > 1")
        return Collector(make_env_factory(cfg)(), policy, auto_register_policy_transforms=False, **common_kw)
    factories = [make_env_factory(cfg, worker=i) for i in range(e.num_workers)]
    if e.backend == "process":
        return Collector(
            factories,
            policy,
            backend="process",
            num_collectors=e.num_workers,
            sync=True,
            auto_register_policy_transforms=False,
            **common_kw,
        )
    if e.backend == "ray":
        try:
            import ray  # noqa: F401
        except ImportError as err:
            raise ImportError(
                "env.backend='ray' needs `pip install ray` and a cluster (see docs/rl.md)"
            ) from err
        return Collector(factories, policy, backend="ray", num_collectors=e.num_workers, **common_kw)
    raise ValueError(f"env.backend must be 'direct', 'process' or 'ray', got {e.backend!r}")


# --------------------------------------------------------------------------------------------------
# evaluation
# --------------------------------------------------------------------------------------------------
def first_episode_success(rollout: TensorDictBase) -> torch.Tensor:
    """Per env (``[N, T]`` rollout), whether its first episode ended in success.

    Example:
        >>> from tensordict import TensorDict
        >>> done = torch.tensor([[False, True, True], [False, False, True]]).unsqueeze(-1)
        >>> succ = torch.tensor([[False, True, False], [False, False, False]]).unsqueeze(-1)
        >>> first_episode_success(TensorDict({"next": {"done": done, "success": succ}}, [2, 3])).tolist()
        [True, False]
    """
    if rollout.ndim == 1:
        rollout = rollout.unsqueeze(0)
    done = rollout.get(("next", "done")).reshape(*rollout.shape[:2], -1).any(-1)
    succ = rollout.get(("next", keys.SUCCESS)).reshape(*rollout.shape[:2], -1).any(-1)
    t = rollout.shape[1]
    first = torch.where(
        done.any(-1), done.float().argmax(-1), torch.full_like(done[:, 0], t - 1, dtype=torch.long)
    )
    return succ.gather(-1, first[:, None]).squeeze(-1)


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of a success rate.

    Example:
        >>> tuple(round(x, 3) for x in wilson_interval(50, 100))
        (0.404, 0.596)
    """
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    den = 1 + z**2 / n
    centre = (p + z**2 / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z**2 / (4 * n * n)) / den
    return (max(0.0, centre - half), min(1.0, centre + half))


@torch.no_grad()
def evaluate(cfg: RLConfig, policy: nn.Module, *, split: str = "eval", episodes: int | None = None) -> dict:
    """Greedy success on ``split`` (held-out by default): ``{"success", "n", "ci95"}``.

    The toy env runs all episodes as one batch with a fixed seed (the same targets every call, so
    before/after numbers are paired); LIBERO cycles over the split's init states, one episode each.
    """
    n = cfg.eval.episodes if episodes is None else int(episodes)
    was_training = policy.training
    policy.eval()
    try:
        if cfg.env.kind == "toy":
            env = make_env_factory(cfg, split=split, batch=n)()
            roll = env.rollout(cfg.env.max_decisions, policy, break_when_any_done=False)
            succ = first_episode_success(roll)
        else:
            env = make_env_factory(cfg, split=split)()
            results = []
            for _ in range(n):
                roll = env.rollout(cfg.env.max_decisions, policy, break_when_any_done=True)
                results.append(bool(roll.get(("next", keys.SUCCESS)).any()))
            env.close()
            succ = torch.tensor(results)
    finally:
        policy.train(was_training)
    k = int(succ.sum())
    return {"success": k / max(n, 1), "n": n, "successes": k, "ci95": wilson_interval(k, n)}


# --------------------------------------------------------------------------------------------------
# training
# --------------------------------------------------------------------------------------------------
def _rollout_stats(batch: TensorDictBase) -> dict[str, float]:
    done = batch.get(("next", "done")).reshape(-1)
    succ = batch.get(("next", keys.SUCCESS)).reshape(-1) & done
    episodes = int(done.sum())
    return {
        "rollout/episodes": float(episodes),
        "rollout/success": float(succ.sum()) / episodes if episodes else float("nan"),
        "rollout/reward": float(batch.get(("next", "reward")).float().mean()),
    }


def _update(
    loss: DenoisingPPOLoss,
    data: TensorDictBase,
    opt_actor: torch.optim.Optimizer,
    opt_critic: torch.optim.Optimizer | None,
    cfg: RLConfig,
    *,
    actor_step: bool,
    generator: torch.Generator,
) -> dict[str, float]:
    t = cfg.train
    sums: dict[str, float] = {}
    count = 0
    n = data.shape[0]
    for _ in range(t.epochs):
        perm = torch.randperm(n, generator=generator)
        kl_stop = False
        for start in range(0, n, t.minibatch):
            mb = data[perm[start : start + t.minibatch]]
            out = loss(mb)
            total = out["loss_critic"] if "loss_critic" in out.keys() else 0.0
            if actor_step:
                total = total + out["loss_objective"] + out["loss_entropy"]
            opt_actor.zero_grad(set_to_none=True)
            if opt_critic is not None:
                opt_critic.zero_grad(set_to_none=True)
            if torch.is_tensor(total) and total.requires_grad:
                total.backward()
                if actor_step:
                    nn.utils.clip_grad_norm_(loss.actor_parameters(), t.grad_clip)
                    opt_actor.step()
                if opt_critic is not None:
                    nn.utils.clip_grad_norm_(loss.critic_parameters(), t.grad_clip)
                    opt_critic.step()
            for k, v in out.items():
                sums[k] = sums.get(k, 0.0) + float(v.detach())
            count += 1
            if actor_step and t.target_kl is not None and float(out["approx_kl"]) > t.target_kl:
                kl_stop = True
                break
        if kl_stop:
            break
    return {f"train/{k}": v / max(count, 1) for k, v in sums.items()}


class _Logger:
    """CSV/JSON-lines metrics in the run dir (and wandb when configured)."""

    def __init__(self, run_dir: Path, kind: str, config: dict) -> None:
        self.path = run_dir / "metrics.jsonl"
        self.wandb = None
        if kind == "wandb":  # pragma: no cover - optional
            import wandb

            self.wandb = wandb.init(project="stemvla", dir=str(run_dir), config=config)

    def log(self, metrics: dict[str, Any], step: int) -> None:
        row = {"step": step, **{k: v for k, v in metrics.items() if not isinstance(v, tuple)}}
        with self.path.open("a") as f:
            f.write(json.dumps(row) + "\n")
        if self.wandb is not None:  # pragma: no cover
            self.wandb.log(row, step=step)


def _run_dir(cfg: RLConfig) -> Path:
    if cfg.run.run_dir:
        path = Path(cfg.run.run_dir)
    else:
        path = Path("runs") / "online_finetune" / time.strftime("%Y%m%d-%H%M%S")
    path.mkdir(parents=True, exist_ok=True)
    return path


def _save(path: Path, state: dict) -> None:
    tmp = path.with_suffix(".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def train(cfg: RLConfig, *, log_fn: Callable[[dict], None] | None = None) -> dict[str, Any]:
    """Run the recipe; returns a summary with held-out (and training) greedy success before/after."""
    if cfg.run.threads:
        torch.set_num_threads(int(cfg.run.threads))
    torch.manual_seed(cfg.run.seed)
    run_dir = _run_dir(cfg)
    (run_dir / "config.json").write_text(json.dumps(cfg.to_dict(), indent=2, default=str))
    logger = _Logger(run_dir, cfg.run.log, cfg.to_dict())
    a, t = cfg.algo, cfg.train
    if a.advantage not in ("gae", "grpo"):
        raise ValueError(f"algo.advantage must be 'gae' or 'grpo', got {a.advantage!r}")

    policy = build_policy(cfg)
    critic = ValueHead.for_policy(policy, hidden_dim=128) if a.advantage == "gae" else None
    chain_actor = ChainActor(policy.actor, a.ft_steps)
    rollout_policy = policy.with_actor(chain_actor)
    greedy_policy = policy.with_actor(chain_actor.greedy())
    loss = DenoisingPPOLoss(
        policy,
        critic,
        ft_steps=a.ft_steps,
        num_exec_steps=a.num_exec_steps,
        clip_epsilon=a.clip_epsilon,
        clip_epsilon_base=a.clip_epsilon_base,
        ratio_level=a.ratio_level,
        log_prob_reduction=a.log_prob_reduction,
        gamma_denoising=a.gamma_denoising,
        entropy_coeff=a.entropy_coeff,
        critic_coeff=a.critic_coeff,
        normalize_advantage=a.normalize_advantage,
        train_backbone=a.train_backbone,
    )
    opt_actor = torch.optim.AdamW(loss.actor_parameters(), lr=t.actor_lr, weight_decay=t.weight_decay)
    opt_critic = torch.optim.AdamW(loss.critic_parameters(), lr=t.critic_lr) if critic is not None else None
    start_it = 0
    ckpt = run_dir / "last.pt"
    history: dict[str, Any] = {}
    if cfg.run.resume and ckpt.exists():
        state = torch.load(ckpt, weights_only=False)
        policy.load_state_dict(state["policy"])
        if chain_actor.frozen is not None:
            chain_actor.frozen.load_state_dict(state["frozen"])
        if critic is not None:
            critic.load_state_dict(state["critic"])
            opt_critic.load_state_dict(state["opt_critic"])
        opt_actor.load_state_dict(state["opt_actor"])
        start_it, history = state["iteration"], state["history"]
    if "before" not in history:
        history["before"] = evaluate(cfg, greedy_policy)
        if cfg.eval.train_episodes:
            history["before_train"] = evaluate(
                cfg, greedy_policy, split="train", episodes=cfg.eval.train_episodes
            )
        logger.log({f"eval/{k}": v for k, v in history["before"].items()}, start_it)

    gae = GAE(gamma=a.gamma, lmbda=a.lmbda, value_network=None)
    mc = None
    if a.advantage == "grpo":
        from torchrl.objectives.llm import MCAdvantage

        mc = MCAdvantage(a.grpo_size, prompt_key="group_id", trajectory_return="sum")
    collector = make_collector(cfg, rollout_policy)
    gen = torch.Generator().manual_seed(cfg.run.seed)
    it = start_it
    t0 = time.time()
    try:
        for batch in collector:
            if it >= t.iterations:
                break
            stats = _rollout_stats(batch)
            add_values(batch, policy, critic)
            if not a.bootstrap_truncated:  # a time-out is a failure of the success-within-budget task
                batch.set(("next", "terminated"), batch.get(("next", "done")).clone())
            if mc is None:
                gae(batch)
                data = batch.reshape(-1)
                stats["rollout/value_target_std"] = float(data.get("value_target").std())
                stats["rollout/value_mean"] = float(data.get("state_value").mean())
            else:
                data = group_advantage(batch, mc)
                if data is None:
                    it += 1
                    continue
            policy.train()
            stats.update(
                _update(
                    loss, data, opt_actor, opt_critic, cfg, actor_step=it >= t.critic_warmup, generator=gen
                )
            )
            collector.update_policy_weights_()
            it += 1
            stats["time/elapsed_s"] = time.time() - t0
            if cfg.eval.every and it % cfg.eval.every == 0 and it < t.iterations:
                ev = evaluate(cfg, greedy_policy)
                stats.update({f"eval/{k}": v for k, v in ev.items()})
            logger.log(stats, it)
            if log_fn is not None:
                log_fn({"iteration": it, **stats})
            if t.save_every and it % t.save_every == 0:
                _save(ckpt, _state(policy, chain_actor, critic, opt_actor, opt_critic, it, history))
    finally:
        collector.shutdown()
    history["after"] = evaluate(cfg, greedy_policy)
    if cfg.eval.train_episodes:
        history["after_train"] = evaluate(cfg, greedy_policy, split="train", episodes=cfg.eval.train_episodes)
    logger.log({f"eval/{k}": v for k, v in history["after"].items()}, it)
    _save(ckpt, _state(policy, chain_actor, critic, opt_actor, opt_critic, it, history))
    summary = {"run_dir": str(run_dir), "iterations": it, "train_time_s": time.time() - t0, **history}
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def _state(policy, chain_actor, critic, opt_actor, opt_critic, it, history) -> dict:
    return {
        "policy": policy.state_dict(),
        "frozen": None if chain_actor.frozen is None else chain_actor.frozen.state_dict(),
        "critic": None if critic is None else critic.state_dict(),
        "opt_actor": opt_actor.state_dict(),
        "opt_critic": None if opt_critic is None else opt_critic.state_dict(),
        "iteration": it,
        "history": history,
        "config": policy.config.to_dict() if policy.config is not None else None,
    }


# --------------------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------------------
def _parse_value(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def parse_args(argv: Sequence[str]) -> RLConfig:
    """``[preset] key=value ...`` -> :class:`RLConfig` (values parsed as JSON when possible).

    Example:
        >>> parse_args(["quick", "train.iterations=2", "model.actor=flow"]).train.iterations
        2
    """
    args = list(argv)
    preset = args.pop(0) if args and "=" not in args[0] else "toy"
    overrides = {}
    for arg in args:
        if "=" not in arg:
            raise SystemExit(f"online_finetune: expected key=value, got {arg!r}")
        key, value = arg.split("=", 1)
        overrides[key.lstrip("-")] = _parse_value(value)
    return rl_config(preset, **overrides)


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    cfg = parse_args(sys.argv[1:] if argv is None else argv)
    summary = train(cfg, log_fn=lambda row: print(json.dumps({k: v for k, v in row.items()}), flush=True))
    print(json.dumps({k: summary[k] for k in ("run_dir", "before", "after")}, indent=2))
    return summary


if __name__ == "__main__":
    main()
