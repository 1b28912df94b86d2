"""online_finetune recipe: config/CLI, toy run end to end (run dir, checkpoint, resume), held-out
evaluation, and the learnability check (greedy success improves on ToyVLAEnv for both actors)."""

from __future__ import annotations

import argparse
import importlib.util
import json
import warnings

import pytest
import torch

from stemvla import keys, make_stemvla, training
from stemvla.configs.cli import ConfigError
from stemvla.configs.rl import rl_config
from stemvla.recipes.online_finetune import (
    DECISION_COUNT,
    ENV_STEPS,
    build_policy,
    configure_actor,
    evaluate,
    executed_prefix,
    first_episode_success,
    libero_init_ids,
    make_env_factory,
    parse_args,
    parse_overrides,
    toy_demos,
    train,
    wilson_interval,
)


def _tiny_cfg(tmp_path, **kw):
    over = {
        "env.toy_envs": 8,
        "env.max_decisions": 3,
        "train.iterations": 2,
        "train.epochs": 1,
        "train.minibatch": 12,
        "train.critic_warmup": 1,
        "train.save_every": 1,
        "eval.episodes": 8,
        "eval.every": 1,
        "run.out_dir": str(tmp_path),
        "run.run_name": "t",
        "run.log": "",
    }
    over.update(kw)
    return rl_config("quick", **over)


class TestConfigAndCli:
    def test_parse_args_and_bad_keys(self):
        cfg = parse_args(
            ["quick", "model.actor=flow", "algo.ft_steps=5", "run.seed=2", "algo.clip_epsilon_base=none"]
        )
        assert (cfg.model.actor, cfg.algo.ft_steps, cfg.run.seed, cfg.algo.clip_epsilon_base) == (
            "flow",
            5,
            2,
            None,
        )
        with pytest.raises(ConfigError, match="unknown config key 'train.iterationz'; the closest"):
            parse_args(["quick", "train.iterationz=3"])
        with pytest.raises(ConfigError, match="key=value"):
            parse_args(["quick", "oops"])
        with pytest.raises(ConfigError, match="unknown preset 'nope'; choose one of toy, quick, libero"):
            parse_args(["nope"])
        with pytest.raises(ConfigError, match="^online_finetune: train.iterations: expected an int"):
            parse_args(["quick", "train.iterations=ten"])

    def test_parse_overrides_keeps_text_and_names_the_bad_argument(self):
        assert parse_overrides(["--train.iterations=10", "model.rl_eta=none", "run.log=csv"]) == {
            "train.iterations": "10",
            "model.rl_eta": "none",
            "run.log": "csv",
        }
        assert rl_config("quick", **parse_overrides(["model.rl_eta=none"])).model.rl_eta is None
        with pytest.raises(ConfigError, match="'iterations'"):
            parse_overrides(["iterations"])

    def test_configure_actor_applies_the_sampler_settings(self):
        over = {
            "model.min_std": 0.07,
            "model.noise_clip": 2.0,
            "model.inference_steps": 4,
            "model.rl_eta": 0.5,
        }
        dit = make_stemvla("tiny").actor
        configure_actor(dit, rl_config("toy", **over))
        assert (dit.min_std, dit.noise_clip, dit.num_inference_steps, dit.rl_eta) == (0.07, 2.0, 4, 0.5)
        flow = make_stemvla("tiny", actor="flow").actor
        configure_actor(
            flow, rl_config("toy", **over, **{"model.flow_noise_method": "sde", "model.flow_min_std": 0.02})
        )
        assert (flow.min_std, flow.noise_method, flow.num_inference_steps) == (0.02, "sde", 4)

    def test_cli_reports_bad_input_in_one_line(self, tmp_path, capsys):
        from stemvla.recipes.online_finetune import main

        with pytest.raises(SystemExit) as exc:
            training.run_cli(main, ["quick", "env.kind=mujoco", f"run.out_dir={tmp_path}"])
        assert exc.value.code == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error: online_finetune: env.kind")

    def test_libero_splits_are_disjoint(self):
        cfg = rl_config("libero")
        ev, tr = set(libero_init_ids(cfg, "eval")), set(libero_init_ids(cfg, "train"))
        assert ev.isdisjoint(tr) and len(ev | tr) == 50 and len(ev) == cfg.env.eval_init_states

    def test_warns_when_the_env_renders_other_frames_than_the_policy_learned_from(self, tmp_path):
        from stemvla.configs.train import train_config

        bc = train_config("default")
        bc.eval.render_mode = "fast"  # a run made before the default became lowpoly
        ckpt = training.save_checkpoint(tmp_path / "ckpt", make_stemvla("tiny"), train_config=bc)
        hits = {}
        for mode in ("lowpoly", "fast"):
            cfg = rl_config("libero", **{"model.init_from": str(ckpt), "env.render_mode": mode})
            with warnings.catch_warnings(record=True) as rec:
                warnings.simplefilter("always")
                build_policy(cfg)
            hits[mode] = [str(w.message) for w in rec if "render_mode" in str(w.message)]
        assert hits["fast"] == []
        assert len(hits["lowpoly"]) == 1
        assert "evaluated on 'fast' frames but env.render_mode='lowpoly'" in hits["lowpoly"][0]

    def test_toy_policy_reads_the_toy_env(self):
        cfg = rl_config("quick")
        with warnings.catch_warnings(record=True) as rec:
            warnings.simplefilter("always")
            policy = build_policy(cfg)
        assert any("init_from is not set" in str(w.message) for w in rec)
        env = make_env_factory(cfg, batch=3)()
        td = policy(env.reset())
        assert td[keys.ACTION_CHUNK].shape == (3, policy.config.chunk_size, cfg.env.toy_action_dim)
        demos = toy_demos(cfg, 4, torch.Generator().manual_seed(0))
        assert demos[keys.STATE].shape == (4, 4)

    def test_helpers(self):
        from tensordict import TensorDict

        done = torch.tensor([[False, True, False], [False, False, False]]).unsqueeze(-1)
        succ = torch.tensor([[False, True, True], [False, False, True]]).unsqueeze(-1)
        got = first_episode_success(TensorDict({"next": {"done": done, "success": succ}}, [2, 3]))
        assert got.tolist() == [True, True]
        lo, hi = wilson_interval(0, 20)
        assert lo == 0.0 and 0.1 < hi < 0.2


class TestToyRun:
    def test_run_checkpoint_resume(self, tmp_path, capsys):
        cfg = _tiny_cfg(tmp_path)
        rows = []
        summary = train(cfg, log_fn=rows.append)
        run = tmp_path / "t"
        assert summary["iterations"] == 2 and len(rows) == 2
        assert {"before", "after"} <= set(summary) and 0 <= summary["after"]["success"] <= 1
        assert float(rows[0]["train/ratio"]) == 1.0  # first update: on-policy, ratio exactly 1
        ckpt = training.resolve_checkpoint(run, prefer=training.LATEST)
        assert (ckpt / "rl_state.pt").is_file() and (ckpt / training.MODEL_FILE).is_file()
        assert json.loads((run / "summary.json").read_text())["iterations"] == 2
        # an online_finetune checkpoint loads like an offline_bc one (evaluate / init_from)
        assert type(training.load_policy(ckpt)).__name__ == "StemVLAPolicy"
        # resume continues from the LATEST iteration, with the run's saved config and the new
        # iteration count on top
        cfg2 = parse_args([f"run.out_dir={tmp_path}", "run.resume=true", "train.iterations=3"])
        assert cfg2 == _tiny_cfg(tmp_path, **{"train.iterations": 3, "run.resume": True})
        with pytest.raises(training.RecipeError, match="preset 'quick', not 'toy'"):
            parse_args(["toy", f"run.out_dir={tmp_path}", "run.resume=true"])
        capsys.readouterr()
        out = train(cfg2)
        assert out["iterations"] == 3 and out["before"] == summary["before"]
        # the resumed run says what it does differently, not where it lives
        printed = capsys.readouterr().out
        assert "(saved vs now): train.iterations: 2 vs 3\n" in printed and "run.resume" not in printed

    def test_wandb_logs_the_config_and_a_resumed_run_continues_the_same_run(self, tmp_path, monkeypatch):
        """Real wandb, offline (no network): the full config is the run's config, the run id is kept in
        the run dir, and the resumed run logs to the same id; ``wandb_mode=disabled`` imports nothing."""
        pytest.importorskip("wandb")
        monkeypatch.setenv("WANDB_MODE", "offline")
        monkeypatch.setenv("WANDB_SILENT", "true")
        monkeypatch.setenv("WANDB_DIR", str(tmp_path / "wandb-home"))
        seen = []
        make = training.make_logger

        def recording(*args, **kwargs):
            seen.append(make(*args, **kwargs))
            return seen[-1]

        monkeypatch.setattr(training, "make_logger", recording)
        over = {"run.log": "wandb", "run.wandb_mode": "offline", "train.iterations": 1, "eval.every": 0}
        train(_tiny_cfg(tmp_path, **over))
        run = tmp_path / "t"
        run_id = (run / training.WANDB_RUN_ID_FILE).read_text().strip()
        first = seen[0].loggers[1].experiment
        assert first.id == run_id
        assert first.config["train"]["iterations"] == 1 and first.config["run"]["wandb_mode"] == "offline"
        train(_tiny_cfg(tmp_path, **{**over, "train.iterations": 2, "run.resume": True}))
        assert seen[1].loggers[1].experiment.id == run_id
        offline_runs = sorted(p.name for p in (run / "wandb").glob("offline-run-*"))
        assert len(offline_runs) == 2 and all(name.endswith(run_id) for name in offline_runs), offline_runs
        assert (run / "logs" / "scalars").is_dir()  # the CSV copy is kept next to W&B

        over = {**over, "run.wandb_mode": "disabled", "run.run_name": "off"}
        train(_tiny_cfg(tmp_path, **over))
        assert type(seen[2]).__name__ == "CSVLogger"
        assert (
            not (tmp_path / "off" / "wandb").exists()
            and not (tmp_path / "off" / training.WANDB_RUN_ID_FILE).exists()
        )
        from stemvla.recipes.online_finetune import main

        with pytest.raises(SystemExit) as exc:
            training.run_cli(
                main, ["quick", "run.wandb_mode=off", f"run.out_dir={tmp_path}", "run.run_name=bad"]
            )
        assert exc.value.code == 2 and not (tmp_path / "bad").exists()  # refused before the run dir is made

    def test_the_run_dir_has_curves_and_a_progress_bar(self, tmp_path, capsys, monkeypatch):
        import tqdm.auto

        bars = []
        real = tqdm.auto.tqdm

        def recording(*args, **kwargs):
            bars.append(real(*args, **{**kwargs, "disable": False}))
            return bars[-1]

        monkeypatch.setattr("stemvla.recipes.online_finetune.tqdm", recording)
        train(_tiny_cfg(tmp_path, **{"eval.every": 1, "train.critic_warmup": 0}))
        names = {"success.png", "return.png", "ratio.png", "kl.png", "value_loss.png"}
        assert names <= {p.name for p in (tmp_path / "t").glob("*.png")}
        assert bars[0].n == bars[0].total == 2
        assert "online_finetune: 100%" in capsys.readouterr().err

    def test_grpo_run(self, tmp_path):
        cfg = _tiny_cfg(
            tmp_path,
            **{"algo.advantage": "grpo", "algo.grpo_size": 2, "run.run_name": "g", "env.toy_envs": 4},
        )
        rows = []
        summary = train(cfg, log_fn=rows.append)
        assert summary["iterations"] == 2
        assert any("train/loss_objective" in r for r in rows)  # some group completed and was trained on
        assert not any("train/loss_critic" in r for r in rows)  # critic-free

    @pytest.mark.parametrize(
        "backend",
        [
            "process",
            pytest.param(
                "ray",
                marks=pytest.mark.skipif(
                    importlib.util.find_spec("ray") is None, reason="needs ray (the dev extra)"
                ),
            ),
        ],
    )
    def test_multi_worker_backend_runs_and_syncs_weights(self, backend, tmp_path):
        """Two collector workers (processes with the atomic shared-memory sync, or local ray
        actors): training happens and the new weights reach the workers, so the batch after an
        update is collected with the updated actor. With the sync call disabled the same run gives
        max |ratio - 1| = 1.0 on the second iteration (measured once for each backend)."""
        over = {
            "env.backend": backend,
            "env.num_workers": 2,
            "env.toy_envs": 4,
            "run.run_name": backend,
            "eval.every": 0,
            "train.critic_warmup": 0,
            "train.minibatch": 1000,  # one minibatch per iteration: its ratio is the on-policy one
            "train.actor_lr": 0.05,  # a big first update, so stale worker weights would show
        }
        if backend == "ray":
            over["env.ray_worker_memory_gb"] = 0.5
        rows = []
        try:
            summary = train(_tiny_cfg(tmp_path, **over), log_fn=rows.append)
        finally:
            if backend == "ray":
                import ray

                ray.shutdown()
        assert summary["iterations"] == 2 and len(rows) == 2
        assert rows[0]["rollout/episodes"] > 0 and "train/loss_objective" in rows[0]
        assert rows[0]["train/ratio_dev"] < 1e-4 and rows[1]["train/ratio_dev"] < 1e-4

    def test_eval_is_paired(self):
        cfg = rl_config("quick", **{"eval.episodes": 16})
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            policy = build_policy(cfg)
        from stemvla.modules.actors import ChainActor

        greedy = policy.with_actor(ChainActor(policy.actor).greedy())
        assert evaluate(cfg, greedy) == evaluate(cfg, greedy)


class TestDecisions:
    def test_reward_is_sparse_success_or_the_envs_own(self):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            cfg = rl_config("quick", **{"env.max_decisions": 2})
            policy = build_policy(cfg, pretrain=False)
        rewards = {}
        for mode in ("success", "env"):
            cfg = rl_config("quick", **{"env.max_decisions": 2, "env.reward": mode})
            torch.manual_seed(0)
            roll = make_env_factory(cfg, batch=16)().rollout(2, policy, break_when_any_done=False)
            rewards[mode] = roll["next", "reward"]
        assert set(rewards["success"].unique().tolist()) <= {0.0, 1.0}
        assert (rewards["env"] < 0).any()  # the toy env's dense reward: minus the tracking error
        with pytest.raises(ConfigError, match="env.reward: expected one of 'success', 'env', got 'dense'"):
            rl_config("quick", **{"env.reward": "dense"})
        bad = rl_config("quick")
        bad.env.reward = "dense"  # set in code, past the typed overrides: the env factory refuses it
        with pytest.raises(training.RecipeError, match="env.reward"):
            make_env_factory(bad, batch=2)()

    def test_a_decision_runs_the_executed_prefix_and_the_limit_counts_decisions(self):
        from stemvla.modules.actors import ChainActor

        cfg = rl_config("quick", **{"algo.num_exec_steps": 2, "env.max_decisions": 3})
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            policy = build_policy(cfg, pretrain=False)
        assert policy.config.chunk_size == 4
        actor = executed_prefix(policy.with_actor(ChainActor(policy.actor)), cfg)
        roll = make_env_factory(cfg, batch=6)().rollout(3, actor, break_when_any_done=False)
        assert roll[keys.ACTION_CHUNK].shape[-2] == 2  # what the env executed
        assert roll["vla_action", "chain"].shape[-2] == 4  # the loss still sees the whole chunk
        # toy success needs 2 consecutive steps, so no env finishes inside its first decision
        assert roll["next", ENV_STEPS][:, 0].flatten().tolist() == [2] * 6
        assert roll["next", DECISION_COUNT][:, 0].flatten().tolist() == [1] * 6
        assert bool(roll["next", "done"][:, 2].all())  # the third decision ends every episode

    def test_libero_eval_larger_than_its_split_is_refused(self, tmp_path):
        cfg = rl_config(
            "libero", **{"env.eval_init_states": 5, "eval.episodes": 6, "run.out_dir": str(tmp_path)}
        )
        with pytest.raises(
            training.RecipeError, match="6 episodes asked on the 'eval' init states, which are only 5"
        ):
            train(cfg)
        assert not any(tmp_path.iterdir())  # refused before the run directory was made

    @pytest.mark.libero
    def test_libero_episode_limit_counts_decisions_not_frames(self, tiny_checkpoint):
        """LIBERO's frame history keeps its own per-step ``step_count``: the decision limit must not
        read it (it did, and ``max_decisions=35`` ended episodes after 35 simulator steps)."""
        from stemvla.modules.actors import ChainActor

        over = {
            "model.init_from": str(tiny_checkpoint),
            "env.max_decisions": 3,
            "env.max_env_steps": 40,
            "algo.num_exec_steps": 2,
            "env.eval_init_states": 2,
            "eval.episodes": 1,
            "eval.num_envs": 1,
        }
        cfg = rl_config("libero", **over)
        policy = build_policy(cfg)
        actor = executed_prefix(policy.with_actor(ChainActor(policy.actor)), cfg)
        env = make_env_factory(cfg, split="train")()
        try:
            roll = env.rollout(5, actor, break_when_any_done=True)
        finally:
            env.close()
        assert roll.shape == (3,)
        assert roll["next", ENV_STEPS].flatten().tolist() == [2, 4, 6]
        assert roll["next", keys.STEP_COUNT].flatten().tolist() == [2, 4, 6]  # the history's counter
        assert roll["next", "done"].flatten().tolist() == [False, False, True]
        greedy = policy.with_actor(ChainActor(policy.actor).greedy())
        result = evaluate(cfg, greedy)  # offline evaluation's protocol on held-out state 0
        assert result["n"] == 1 and result == evaluate(cfg, greedy)


@pytest.mark.slow
@pytest.mark.parametrize("actor", ["dit", "flow"])
def test_learnability_greedy_success_improves(actor, tmp_path):
    """ToyVLAEnv tracking mode, sparse success; tiny StemVLA behaviour-cloned on demos biased beyond
    the tolerance. Seeds 0-2 gained +0.28 to +0.80 (docs/results/rl.md); the test asks for +0.25."""
    over = {"model.actor": actor, "run.out_dir": str(tmp_path), "run.log": "", "eval.every": 0}
    cfg = rl_config("toy", **over)  # the setting of bench/rl_learnability.py, 200 held-out episodes
    summary = train(cfg)
    before, after = summary["before"]["success"], summary["after"]["success"]
    assert after >= before + 0.25, (before, after)


if __name__ == "__main__":
    args, unknown = argparse.ArgumentParser().parse_known_args()
    pytest.main([__file__, "--capture", "no", "--exitfirst"] + unknown)
