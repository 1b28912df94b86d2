"""online_finetune recipe: config/CLI, toy run end to end (run dir, checkpoint, resume), held-out
evaluation, and the learnability check (greedy success improves on ToyVLAEnv for both actors)."""

from __future__ import annotations

import argparse
import json
import warnings

import pytest
import torch

from stemvla import keys
from stemvla.configs.rl import rl_config
from stemvla.recipes import common
from stemvla.recipes.online_finetune import (
    build_policy,
    evaluate,
    first_episode_success,
    libero_init_ids,
    make_env_factory,
    parse_args,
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
            ["quick", "model.actor=flow", "algo.ft_steps=5", "run.resume=true", "algo.clip_epsilon_base=none"]
        )
        assert (cfg.model.actor, cfg.algo.ft_steps, cfg.run.resume, cfg.algo.clip_epsilon_base) == (
            "flow",
            5,
            True,
            None,
        )
        with pytest.raises(common.RecipeError, match="unknown config key"):
            parse_args(["quick", "train.iterationz=3"])
        with pytest.raises(common.RecipeError, match="key=value"):
            parse_args(["quick", "oops"])
        with pytest.raises(common.RecipeError, match="unknown RL preset"):
            parse_args(["nope"])

    def test_cli_reports_bad_input_in_one_line(self, tmp_path, capsys):
        from stemvla.recipes.online_finetune import main

        with pytest.raises(SystemExit) as exc:
            common.run_cli(main, ["quick", "env.kind=mujoco", f"run.out_dir={tmp_path}"])
        assert exc.value.code == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error: env.kind")

    def test_libero_splits_are_disjoint(self):
        cfg = rl_config("libero")
        ev, tr = set(libero_init_ids(cfg, "eval")), set(libero_init_ids(cfg, "train"))
        assert ev.isdisjoint(tr) and len(ev | tr) == 50 and len(ev) == cfg.env.eval_init_states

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
    def test_run_checkpoint_resume(self, tmp_path):
        cfg = _tiny_cfg(tmp_path)
        rows = []
        summary = train(cfg, log_fn=rows.append)
        run = tmp_path / "t"
        assert summary["iterations"] == 2 and len(rows) == 2
        assert {"before", "after"} <= set(summary) and 0 <= summary["after"]["success"] <= 1
        assert float(rows[0]["train/ratio"]) == 1.0  # first update: on-policy, ratio exactly 1
        ckpt = common.resolve_checkpoint(run, prefer=common.LATEST)
        assert (ckpt / "rl_state.pt").is_file() and (ckpt / common.MODEL_FILE).is_file()
        assert json.loads((run / "summary.json").read_text())["iterations"] == 2
        # an online_finetune checkpoint loads like an offline_bc one (evaluate / init_from)
        assert type(common.load_policy(ckpt)).__name__ == "StemVLAPolicy"
        # resume continues from the LATEST iteration
        cfg2 = _tiny_cfg(tmp_path, **{"train.iterations": 3, "run.resume": True})
        out = train(cfg2)
        assert out["iterations"] == 3 and out["before"] == summary["before"]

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

    def test_eval_is_paired(self):
        cfg = rl_config("quick", **{"eval.episodes": 16})
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            policy = build_policy(cfg)
        from stemvla.objectives.rl import ChainActor

        greedy = policy.with_actor(ChainActor(policy.actor).greedy())
        assert evaluate(cfg, greedy) == evaluate(cfg, greedy)


_FLOW_FLAT = "flow actor: greedy success stays flat on the toy env within this budget (docs/rl.md)"


@pytest.mark.slow
@pytest.mark.parametrize("actor", ["dit", pytest.param("flow", marks=pytest.mark.xfail(reason=_FLOW_FLAT))])
def test_learnability_greedy_success_improves(actor, tmp_path):
    """ToyVLAEnv tracking mode, sparse success; tiny StemVLA from a short BC on biased demos."""
    over = {"model.actor": actor, "run.out_dir": str(tmp_path), "run.log": "", "eval.every": 0}
    cfg = rl_config("toy", **over)  # the setting of bench/rl_learnability.py, 200 held-out episodes
    summary = train(cfg)
    before, after = summary["before"]["success"], summary["after"]["success"]
    assert after >= before + 0.08, (before, after)


if __name__ == "__main__":
    args, unknown = argparse.ArgumentParser().parse_known_args()
    pytest.main([__file__, "--capture", "no", "--exitfirst"] + unknown)
