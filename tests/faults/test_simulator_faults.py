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
from stemvla.recipes import evaluate
from stemvla.recipes.common import RecipeError, save_checkpoint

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
    policy = evaluate.load_policy(checkpoint)
    clean = evaluate.rollout_task(policy, cfg, 0, progress=False)
    make, built = stemvla.envs.libero.make_libero_env, []

    def first_env_unstable(*args, **kwargs):
        built.append(make(*args, **kwargs))
        if len(built) == 1:
            built[0].append_transform(RaiseOnStep(3))
        return built[-1]

    monkeypatch.setattr(stemvla.envs.libero, "make_libero_env", first_env_unstable)
    faulted = evaluate.rollout_task(policy, cfg, 0, progress=False)
    assert [r.init_state_id for r in faulted] == [0, 1, 2]
    assert faulted[0].fault == f"RuntimeError: {UNSTABLE}" and not faulted[0].success
    assert faulted[0].steps == 2  # two steps done, the third raised
    assert faulted[1:] == clean[1:]  # per-episode seeds: the rest is what it would have been
    assert evaluate.summarize(faulted, cfg)["faults"] == 1 and len(built) == 2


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
    monkeypatch.setattr(
        evaluate, "task_protocol", lambda cfg, t: evaluate.TaskProtocol("libero_object", t, "", t)
    )
    cfg = EvalConfig(num_episodes=5, max_steps=5, num_videos=0)
    with pytest.raises(RecipeError, match="failed 3 times in a row right after being rebuilt") as exc:
        evaluate.rollout_task(make_stemvla("tiny"), cfg, 0, progress=False)
    assert "\n" not in str(exc.value) and "worker 0 dead" in str(exc.value)
    assert Broken.built == evaluate.MAX_FAULTS_IN_A_ROW
