"""A simulator that dies during an evaluation: the episode is recorded as failed with its reason, a
new env runs the rest, and results.json counts the faults (``faults``, per-episode ``fault``).

The LIBERO tests inject the fault into the real env: a ParallelEnv worker process killed with
SIGKILL mid-episode, and a transform that raises as MuJoCo does on an unstable state.
"""

from __future__ import annotations

import json
import os
import signal
from pathlib import Path

import pytest
import torch
from torchrl.envs.transforms import Transform

import stemvla.envs.chunking
import stemvla.envs.libero
from stemvla import make_stemvla
from stemvla.configs.train import EvalConfig
from stemvla.evaluation import TaskProtocol, rollout, summarize
from stemvla.recipes import evaluate
from stemvla.training import RunError, load_policy, resolve_checkpoint, save_checkpoint

ARGS = ["max_steps=5", "replan_every=2", "num_videos=0", "amp=false", "render_mode=lowpoly", "settle_steps=2"]
UNSTABLE = "MuJoCo Warning: Nan, Inf or huge value in QACC at DOF 0. The simulation is unstable."


@pytest.fixture
def checkpoint(tmp_path: Path) -> Path:
    torch.manual_seed(0)
    return save_checkpoint(tmp_path / "ckpt", make_stemvla("tiny"))


@pytest.fixture
def built(monkeypatch) -> list:
    """Every env the evaluation builds, in order."""
    envs: list = []
    make = stemvla.envs.libero.make_libero_env

    def recording(*args, **kwargs):
        envs.append(make(*args, **kwargs))
        return envs[-1]

    monkeypatch.setattr(stemvla.envs.libero, "make_libero_env", recording)
    return envs


def _on_decision(monkeypatch, k: int, action) -> None:
    """Call ``action()`` just before the ``k``-th policy call of the evaluation (once)."""
    wrap, calls = stemvla.envs.chunking.receding_horizon, [0]

    def hooked(*args, **kwargs):
        actor = wrap(*args, **kwargs)

        def act(td):
            calls[0] += 1
            if calls[0] == k:
                action()
            return actor(td)

        return act

    monkeypatch.setattr(stemvla.envs.chunking, "receding_horizon", hooked)


class RaiseOnStep(Transform):
    """Raises on its ``k``-th step, as robosuite does when MuJoCo's state blows up."""

    def __init__(self, k: int) -> None:
        super().__init__()
        self.k, self.count = k, 0

    def _step(self, tensordict, next_tensordict):
        self.count += 1
        if self.count == self.k:
            raise RuntimeError(UNSTABLE)
        return next_tensordict


@pytest.mark.libero
def test_a_killed_worker_fails_its_episode_and_the_evaluation_goes_on(
    tmp_path, checkpoint, built, monkeypatch
):
    def kill_worker_0():
        os.kill(built[0].base_env._workers[0].pid, signal.SIGKILL)

    _on_decision(monkeypatch, 2, kill_worker_0)  # mid-episode: worker 0 is on init state 0
    out = tmp_path / "eval"
    assert evaluate.main([str(checkpoint), "num_episodes=4", "num_envs=2", *ARGS, f"out_dir={out}"]) == 0
    summary = json.loads((out / "results.json").read_text())
    detail = summary["episodes_detail"]
    assert [e["init_state_id"] for e in detail] == [0, 1, 2, 3] and summary["episodes"] == 4
    assert summary["faults"] == 1 and summary["tasks"]["0"]["faults"] == 1
    assert "worker 0 dead" in detail[0]["fault"] and not detail[0]["success"]
    assert [e["fault"] for e in detail[1:]] == [None] * 3 and all(e["steps"] == 5 for e in detail[1:])
    assert len(built) == 2  # the env was rebuilt once, for init states 1, 2, 3
    assert "1 episode(s) hit a simulator fault" in (out / "results.md").read_text()


@pytest.mark.libero
def test_mujoco_raising_fails_that_episode_and_the_others_run_as_without_it(checkpoint, monkeypatch) -> None:
    cfg = EvalConfig(
        num_episodes=3, max_steps=5, replan_every=2, num_videos=0, render_mode="lowpoly", settle_steps=2
    )
    policy = load_policy(checkpoint)
    clean = rollout.rollout_task(policy, cfg, 0, progress=False)
    make, built = stemvla.envs.libero.make_libero_env, []

    def first_env_unstable(*args, **kwargs):
        built.append(make(*args, **kwargs))
        if len(built) == 1:
            built[0].append_transform(RaiseOnStep(3))
        return built[-1]

    monkeypatch.setattr(stemvla.envs.libero, "make_libero_env", first_env_unstable)
    faulted = rollout.rollout_task(policy, cfg, 0, progress=False)
    assert [r.init_state_id for r in faulted] == [0, 1, 2]
    assert faulted[0].fault == f"RuntimeError: {UNSTABLE}" and not faulted[0].success
    assert faulted[0].steps == 2  # two steps done, the third raised
    assert faulted[1:] == clean[1:]  # per-episode seeds: the rest is what it would have been
    assert summarize(faulted, cfg)["faults"] == 1 and len(built) == 2


def test_a_simulator_that_keeps_failing_stops_the_evaluation_in_one_line(monkeypatch) -> None:
    class Broken:
        built = 0

        def __init__(self, *args, **kwargs):
            Broken.built += 1

        def reset(self):
            raise RuntimeError("Cannot proceed, worker 0 dead.")

        def close(self):
            raise RuntimeError("the pipe is closed")  # closing a dead env must not hide the fault

    monkeypatch.setattr(stemvla.envs.libero, "make_libero_env", Broken)
    # rollout_task looks task_protocol up in its own module
    monkeypatch.setattr(rollout, "task_protocol", lambda cfg, t: TaskProtocol("libero_object", t, "", t))
    cfg = EvalConfig(num_episodes=5, max_steps=5, num_videos=0)
    with pytest.raises(RunError, match="failed 3 times in a row right after being rebuilt") as exc:
        rollout.rollout_task(make_stemvla("tiny"), cfg, 0, progress=False)
    assert "\n" not in str(exc.value) and "worker 0 dead" in str(exc.value)
    assert Broken.built == rollout.MAX_FAULTS_IN_A_ROW


# ------------------------------------------------------------------------------- during online_finetune
def test_a_collector_worker_killed_during_online_finetune_is_rebuilt_and_the_run_goes_on(
    tmp_path, monkeypatch, toy_rl_config
) -> None:
    """Two process workers; worker 0 is SIGKILLed after iteration 1: iteration 2's collection fails, its
    batch is discarded, a new collector (with the current weights) collects it again, and the run,
    its metrics and its checkpoint count the 2 x 4 episodes that were running."""
    from stemvla.recipes import online_finetune

    built: list = []
    make = online_finetune.make_collector

    def recording(*args, **kwargs):
        built.append(make(*args, **kwargs))
        return built[-1]

    monkeypatch.setattr(online_finetune, "make_collector", recording)

    def kill_worker_0(row):
        if row["iteration"] == 1:
            os.kill(built[0].procs[0].pid, signal.SIGKILL)
            built[0].procs[0].join(timeout=10)

    # one minibatch per iteration and a big step: a batch collected with stale weights shows in its ratio
    over = {"train.critic_warmup": 0, "train.minibatch": 1000, "train.actor_lr": 0.05}
    cfg = toy_rl_config("w", **{"env.backend": "process", "env.num_workers": 2, **over})
    rows: list = []
    summary = online_finetune.train(cfg, log_fn=lambda row: (rows.append(row), kill_worker_0(row)))
    assert summary["iterations"] == 3 and len(built) == 2
    assert [r["rollout/faulted_episodes"] for r in rows] == [0.0, 8.0, 0.0]
    assert summary["faulted_episodes"] == 8
    (fault,) = summary["faults"]
    assert (
        fault["iteration"] == 1 and fault["episodes"] == 8 and "worker 0 (exit code -9)" in fault["reason"]
    ), fault
    ckpt = resolve_checkpoint(tmp_path / "w", prefer="LATEST")
    trainer = json.loads((ckpt / "trainer_state.json").read_text())
    assert trainer["history"]["faulted_episodes"] == 8
    assert rows[1]["train/ratio_dev"] < 1e-4  # the rebuilt workers collected with the current weights


def test_a_collection_that_keeps_failing_stops_the_run_in_one_line(monkeypatch, toy_rl_config) -> None:
    import stemvla.rl.envs
    from stemvla.recipes import online_finetune
    from stemvla.rl import collector

    make = stemvla.rl.envs._toy_env

    def broken(*args, **kwargs):
        env = make(*args, **kwargs)
        if kwargs["seed"] < 10**6:  # the training envs; the held-out evaluation's seeds start at 10**6
            env.append_transform(RaiseOnStep(1))
        return env

    monkeypatch.setattr(stemvla.rl.envs, "_toy_env", broken)
    with pytest.raises(RunError, match="failed 4 times in a row") as exc:
        online_finetune.train(toy_rl_config("b"))
    assert "\n" not in str(exc.value) and UNSTABLE in str(exc.value)
    assert collector.MAX_FAULTS_IN_A_ROW == 3


@pytest.mark.libero
def test_mujoco_raising_during_online_finetune_collection_is_a_counted_fault_and_the_run_goes_on(
    tmp_path, checkpoint, monkeypatch
) -> None:
    """Real LIBERO (direct backend): the first training env raises as MuJoCo does on its 2nd decision;
    the batch is collected again on a rebuilt env, the run finishes, its summary, metrics and checkpoint
    count the fault, and ``python -m stemvla.recipes.evaluate`` runs the online checkpoint."""
    import stemvla.rl.envs
    from stemvla.configs.rl import rl_config
    from stemvla.recipes import online_finetune

    built: list = []
    make = stemvla.rl.envs._libero_env

    def first_unstable(*args, **kwargs):
        built.append(make(*args, **kwargs))
        if len(built) == 1:
            built[0].append_transform(RaiseOnStep(2))
        return built[-1]

    monkeypatch.setattr(stemvla.rl.envs, "_libero_env", first_unstable)
    over = {
        "model.init_from": str(checkpoint), "env.backend": "direct", "env.num_workers": 1,
        "env.max_decisions": 2, "env.max_env_steps": 8, "env.settle_steps": 2, "algo.num_exec_steps": 2,
        "env.eval_init_states": 2, "eval.episodes": 1, "eval.num_envs": 1, "eval.every": 0,
        "train.iterations": 2, "train.epochs": 1, "train.minibatch": 4, "train.critic_warmup": 0,
        "train.save_every": 0, "run.out_dir": str(tmp_path), "run.run_name": "l", "run.log": "",
    }  # fmt: skip
    summary = online_finetune.train(rl_config("libero", **over))
    assert summary["iterations"] == 2 and len(built) == 2
    assert summary["faulted_episodes"] == 1
    assert summary["faults"][0]["reason"] == f"RuntimeError: {UNSTABLE}"
    logged = [json.loads(line) for line in (tmp_path / "l" / "metrics.jsonl").read_text().splitlines()]
    assert [r["rollout/faulted_episodes"] for r in logged if "rollout/faulted_episodes" in r] == [1.0, 0.0]
    out = tmp_path / "eval"
    argv = [str(tmp_path / "l"), "num_episodes=1", *ARGS, f"out_dir={out}"]
    assert evaluate.main(argv) == 0
    assert json.loads((out / "results.json").read_text())["episodes"] == 1
