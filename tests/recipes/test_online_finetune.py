"""online_finetune recipe: config/CLI, toy run end to end (run dir, checkpoint, resume), refusals
before the run starts, and the learnability check (greedy success improves on ToyVLAEnv for both
actors). The library blocks it puts together are tested in tests/rl/."""

from __future__ import annotations

import argparse
import importlib.util
import json

import pytest

import stemvla.rl.metrics
from stemvla import training as common
from stemvla.configs.cli import ConfigError
from stemvla.configs.rl import rl_config
from stemvla.recipes.online_finetune import parse_args, parse_overrides, train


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

    def test_cli_reports_bad_input_in_one_line(self, tmp_path, capsys):
        from stemvla.recipes.online_finetune import main

        with pytest.raises(SystemExit) as exc:
            common.run_cli(main, ["quick", "env.kind=mujoco", f"run.out_dir={tmp_path}"])
        assert exc.value.code == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error: online_finetune: env.kind")


class TestToyRun:
    def test_run_checkpoint_resume(self, tmp_path, capsys):
        cfg = _tiny_cfg(tmp_path)
        rows = []
        summary = train(cfg, log_fn=rows.append)
        run = tmp_path / "t"
        assert summary["iterations"] == 2 and len(rows) == 2
        assert {"before", "after"} <= set(summary) and 0 <= summary["after"]["success"] <= 1
        paired = summary["paired"]  # before/after on the same held-out episodes
        assert paired["n"] == summary["before"]["n"] and paired["after"] == summary["after"]["success"]
        assert float(rows[0]["train/ratio"]) == 1.0  # first update: on-policy, ratio exactly 1
        ckpt = common.resolve_checkpoint(run, prefer=common.LATEST)
        assert (ckpt / "rl_state.pt").is_file() and (ckpt / common.MODEL_FILE).is_file()
        assert json.loads((run / "summary.json").read_text())["iterations"] == 2
        # an online_finetune checkpoint loads like an offline_bc one (evaluate / init_from)
        assert type(common.load_policy(ckpt)).__name__ == "StemVLAPolicy"
        # resume continues from the LATEST iteration, with the run's saved config and the new
        # iteration count on top
        cfg2 = parse_args([f"run.out_dir={tmp_path}", "run.resume=true", "train.iterations=3"])
        assert cfg2 == _tiny_cfg(tmp_path, **{"train.iterations": 3, "run.resume": True})
        with pytest.raises(common.RunError, match="preset 'quick', not 'toy'"):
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
        make = common.make_logger

        def recording(*args, **kwargs):
            seen.append(make(*args, **kwargs))
            return seen[-1]

        monkeypatch.setattr(stemvla.rl.metrics, "make_logger", recording)
        over = {"run.log": "wandb", "run.wandb_mode": "offline", "train.iterations": 1, "eval.every": 0}
        train(_tiny_cfg(tmp_path, **over))
        run = tmp_path / "t"
        run_id = (run / common.WANDB_RUN_ID_FILE).read_text().strip()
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
            and not (tmp_path / "off" / common.WANDB_RUN_ID_FILE).exists()
        )
        from stemvla.recipes.online_finetune import main

        with pytest.raises(SystemExit) as exc:
            common.run_cli(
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

    def test_grpo_run_with_kl_anchor(self, tmp_path):
        over = {"algo.advantage": "grpo", "algo.grpo_size": 2, "algo.kl_coeff": 0.1, "run.run_name": "g"}
        more = {"env.toy_envs": 4, "train.iterations": 3, "train.critic_warmup": 2}
        cfg = _tiny_cfg(tmp_path, **over, **more)
        rows = []
        summary = train(cfg, log_fn=rows.append)
        assert summary["iterations"] == 3
        assert any("train/loss_objective" in r for r in rows)  # some group completed and was trained on
        assert not any("train/loss_critic" in r for r in rows)  # critic-free
        # no critic, so train.critic_warmup=2 holds nothing back: the actor trains from the first update
        assert all(r["train/actor_step"] == 1.0 for r in rows if "train/loss_objective" in r)
        assert any("train/loss_kl_ref" in r and r["train/kl_ref"] >= 0 for r in rows)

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


class TestRefusals:
    def test_libero_eval_larger_than_its_split_is_refused(self, tmp_path):
        cfg = rl_config(
            "libero", **{"env.eval_init_states": 5, "eval.episodes": 6, "run.out_dir": str(tmp_path)}
        )
        with pytest.raises(
            common.RunError, match="6 episodes asked on the 'eval' init states, which are only 5"
        ):
            train(cfg)
        assert not any(tmp_path.iterdir())  # refused before the run directory was made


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
