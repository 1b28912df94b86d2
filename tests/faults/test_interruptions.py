"""kill -9, SIGTERM and Ctrl-C in the middle of training: the checkpoint holds exactly the steps it
says, and a resumed run ends bitwise where an uninterrupted one does (CPU, same seed, same data).

The interrupted runs are real subprocesses (``python -m stemvla.recipes.offline_bc`` semantics via
``run_cli``); a small wrapper counts optimizer steps (and, for kill -9, kills itself inside one).
"""

from __future__ import annotations

import functools
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from stemvla import training as common
from stemvla.recipes import offline_bc
from stemvla.rl.checkpoint import RL_STATE_FILE
from stemvla.training import LATEST, MODEL_FILE, TRAIN_WEIGHTS_FILE, TRAINER_FILE

STEPS = 8
# augmentation, a validation split and EMA: every stream a resume has to put back
BASE = [
    "quick", "data.source=synthetic", "final_eval=false", "model.camera_size=32", "log.progress=false",
    "data.cache_features=false", "threads=1", "data.image_shift=4", "data.val_fraction=0.2",
    "val_every=2", "optim.ema_decay=0.9", "optim.lr=1e-2", f"optim.max_steps={STEPS}",
]  # fmt: skip

# Runs offline_bc's CLI; counts AdamW steps into $COUNT_FILE at exit; with $KILL_AT, SIGKILLs itself
# inside that optimizer step; with $SLOW, sleeps that long in each step (time to send a signal).
WRAPPER = """
import atexit, os, signal, sys, time, torch
from stemvla import training as common
from stemvla.recipes import offline_bc
count, kill_at, slow = [0], int(os.environ.get("KILL_AT", 0)), float(os.environ.get("SLOW", 0))
step = torch.optim.AdamW.step
def counted(self, *a, **k):
    if kill_at and count[0] + 1 == kill_at:
        os.kill(os.getpid(), signal.SIGKILL)
    out = step(self, *a, **k)
    count[0] += 1
    time.sleep(slow)
    return out
torch.optim.AdamW.step = counted
atexit.register(lambda: open(os.environ["COUNT_FILE"], "w").write(str(count[0])))
common.run_cli(offline_bc.main, sys.argv[1:])
"""


def _spawn(argv: list[str], tmp_path: Path, **env: str) -> subprocess.Popen:
    env = {**os.environ, "COUNT_FILE": str(tmp_path / "count"), **env}
    return subprocess.Popen(
        [sys.executable, "-c", WRAPPER, *argv],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _weights(ckpt: Path) -> dict[str, dict[str, torch.Tensor]]:
    return {name: load_file(str(ckpt / name)) for name in (MODEL_FILE, TRAIN_WEIGHTS_FILE)}


def _assert_bitwise(a: Path, b: Path) -> None:
    wa, wb = _weights(a), _weights(b)
    for name in wa:
        assert wa[name].keys() == wb[name].keys()
        differ = [k for k in wa[name] if not torch.equal(wa[name][k], wb[name][k])]
        assert not differ, f"{name}: {len(differ)} tensors differ, e.g. {differ[:3]}"


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    """The uninterrupted run, a checkpoint at every step (none pruned)."""
    out = tmp_path_factory.mktemp("reference")
    mp = pytest.MonkeyPatch()
    mp.setattr(offline_bc, "prune_checkpoints", lambda *a, **k: None)
    try:
        offline_bc.main([*BASE, f"out_dir={out}", "run_name=ref", "checkpoint_every=1"])
    finally:
        mp.undo()
    return out / "ref" / "checkpoints"


def test_kill_9_then_resume_ends_bitwise_equal_to_an_uninterrupted_run(tmp_path, reference) -> None:
    kill_at, every = 7, 2  # inside the 7th optimizer step; checkpoints at 2, 4, 6
    argv = [*BASE, f"out_dir={tmp_path}", "run_name=k", f"checkpoint_every={every}"]
    proc = _spawn(argv, tmp_path, KILL_AT=str(kill_at))
    _, err = proc.communicate(timeout=600)
    assert proc.returncode == -signal.SIGKILL, err[-2000:]
    latest = json.loads((tmp_path / "k" / "checkpoints" / LATEST).read_text())
    assert kill_at - every <= latest["step"] < kill_at  # at most one checkpoint interval lost
    offline_bc.main([f"out_dir={tmp_path}", "run_name=k", "resume=true"])
    resumed = common.resolve_checkpoint(tmp_path / "k", prefer=LATEST)
    assert json.loads((resumed / TRAINER_FILE).read_text())["step"] == STEPS
    _assert_bitwise(resumed, reference / f"step_{STEPS:07d}")


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_stops_at_a_step_boundary_with_a_consistent_checkpoint(tmp_path, reference, sig) -> None:
    argv = [*BASE, f"out_dir={tmp_path}", "run_name=s", "checkpoint_every=100"]
    proc = _spawn(argv, tmp_path, SLOW="0.3")
    latest = tmp_path / "s" / "checkpoints" / LATEST
    deadline = time.time() + 180
    while not latest.exists() and proc.poll() is None and time.time() < deadline:  # the val checkpoint
        time.sleep(0.05)
    time.sleep(0.15)  # somewhere inside the next step
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=600)
    assert proc.returncode == 128 + sig, err[-2000:]
    last = err.strip().splitlines()[-1]
    assert f"stopped by {signal.Signals(sig).name}" in last and "resume=true run_name=s" in last, last
    applied = int((tmp_path / "count").read_text())
    ckpt = common.resolve_checkpoint(tmp_path / "s", prefer=LATEST)
    step = json.loads((ckpt / TRAINER_FILE).read_text())["step"]
    assert step == applied and 0 < step < STEPS
    _assert_bitwise(ckpt, reference / f"step_{step:07d}")
    offline_bc.main([f"out_dir={tmp_path}", "run_name=s", "resume=true"])
    _assert_bitwise(common.resolve_checkpoint(tmp_path / "s", prefer=LATEST), reference / f"step_{STEPS:07d}")


def test_stop_requested_exits_with_the_signal_code_and_one_line(capsys) -> None:
    def stopped(argv):
        raise common.StopRequested("[x] stopped by SIGTERM at step 3/8; saved y; resume with: z", "SIGTERM")

    with pytest.raises(SystemExit) as exc:
        common.run_cli(stopped, [])
    assert exc.value.code == 143
    assert capsys.readouterr().err.strip().splitlines() == [
        "[x] stopped by SIGTERM at step 3/8; saved y; resume with: z"
    ]
    before = signal.getsignal(signal.SIGINT)  # Python's, or one a library installed earlier (torchrl)
    with common.stop_on_signal("t") as stop:
        os.kill(os.getpid(), signal.SIGINT)  # handled: a request, not a KeyboardInterrupt
        assert stop.requested and stop.signal_name == "SIGINT"
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)  # the second one interrupts at once
    assert signal.getsignal(signal.SIGINT) is before  # the previous handler is back


@pytest.fixture
def rl_cfg(toy_rl_config):
    """8 envs and 4 iterations: a stop in iteration 2 has checkpoints on both sides."""
    return functools.partial(toy_rl_config, **{"env.toy_envs": 8, "train.iterations": 4})


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_online_finetune_stops_between_iterations_with_a_consistent_checkpoint(
    tmp_path, monkeypatch, sig, rl_cfg
) -> None:
    """SIGTERM / Ctrl-C during iteration 2: the iteration finishes, the checkpoint holds 2 updates (equal
    to an uninterrupted run's weights, critic and optimizer after its second), the run says how to go on
    in one line, and the resumed run ends bitwise where the uninterrupted one does."""
    import stemvla.rl.checkpoint
    from stemvla.recipes import online_finetune

    monkeypatch.setattr(stemvla.rl.checkpoint, "prune_checkpoints", lambda *a, **k: None)
    online_finetune.train(rl_cfg("ref"))

    def signal_in_iteration_2(row):
        if row["iteration"] == 2:
            os.kill(os.getpid(), sig)

    with pytest.raises(common.StopRequested) as exc:
        online_finetune.train(rl_cfg("s"), log_fn=signal_in_iteration_2)
    assert exc.value.exit_code == 128 + sig and "\n" not in str(exc.value)
    assert f"stopped by {signal.Signals(sig).name} at iteration 2/4" in str(exc.value)
    assert "run.resume=true run.run_name=s" in str(exc.value)
    ckpt = common.resolve_checkpoint(tmp_path / "s", prefer=LATEST)
    assert json.loads((ckpt / TRAINER_FILE).read_text())["iteration"] == 2
    ref = tmp_path / "ref" / "checkpoints" / "step_000002"
    a, b = load_file(str(ckpt / MODEL_FILE)), load_file(str(ref / MODEL_FILE))
    assert all(torch.equal(a[k], b[k]) for k in a)
    rl_a = torch.load(ckpt / RL_STATE_FILE, weights_only=True)
    rl_b = torch.load(ref / RL_STATE_FILE, weights_only=True)
    assert all(torch.equal(rl_a["critic"][k], rl_b["critic"][k]) for k in rl_b["critic"])
    assert rl_a["opt_actor"]["state"].keys() == rl_b["opt_actor"]["state"].keys()
    for k, s in rl_b["opt_actor"]["state"].items():
        assert torch.equal(rl_a["opt_actor"]["state"][k]["exp_avg"], s["exp_avg"])
    out = online_finetune.train(rl_cfg("s", **{"run.resume": True}))
    assert out["iterations"] == 4
    got = _rl_weights(common.resolve_checkpoint(tmp_path / "s", prefer=LATEST))
    want = _rl_weights(tmp_path / "ref" / "checkpoints" / "step_000004")
    assert all(torch.equal(got[k], want[k]) for k in want)


# Runs online_finetune's CLI; SIGKILLs itself inside the $KILL_AT-th PPO update (1-based).
RL_WRAPPER = """
import os, signal, sys
from stemvla import training as common
from stemvla.recipes import online_finetune
count, kill_at, update = [0], int(os.environ["KILL_AT"]), online_finetune.ppo_update
def counted(*a, **k):
    count[0] += 1
    if count[0] == kill_at:
        os.kill(os.getpid(), signal.SIGKILL)
    return update(*a, **k)
online_finetune.ppo_update = counted
common.run_cli(online_finetune.main, sys.argv[1:])
"""


def _rl_argv(cfg) -> list[str]:
    """The command line of an :func:`rl_cfg` config (the keys it sets, as ``key=value``)."""
    keys = [
        "env.toy_envs", "env.max_decisions", "train.iterations", "train.epochs", "train.minibatch",
        "train.critic_warmup", "train.save_every", "eval.episodes", "eval.every", "run.out_dir",
        "run.run_name", "run.log",
    ]  # fmt: skip
    flat = {f"{s}.{k}": v for s, d in cfg.to_dict().items() if isinstance(d, dict) for k, v in d.items()}
    return ["quick", *(f"{k}={flat[k]}" for k in keys), "run.threads=1"]


def _rl_weights(ckpt: Path) -> dict[str, torch.Tensor]:
    rl = torch.load(ckpt / RL_STATE_FILE, weights_only=True)
    out = {f"policy.{k}": v for k, v in load_file(str(ckpt / MODEL_FILE)).items()}
    out.update({f"critic.{k}": v for k, v in rl["critic"].items()})
    for name in ("opt_actor", "opt_critic"):
        for i, s in rl[name]["state"].items():
            out.update({f"{name}.{i}.{k}": v for k, v in s.items() if torch.is_tensor(v)})
    return out


def test_online_finetune_kill_9_then_resume_ends_bitwise_equal_to_an_uninterrupted_run(
    tmp_path, rl_cfg
) -> None:
    """SIGKILL inside the 4th iteration's update (checkpoints every 2): the run resumes from iteration 2
    and its final policy, critic and optimizer states equal an uninterrupted run's bit for bit, because
    each iteration's collection is seeded from (seed, iteration) on freshly reset envs."""
    from stemvla.recipes import online_finetune

    iterations, every, kill_at = 5, 2, 4
    ref_cfg = rl_cfg("ref", **{"train.iterations": iterations, "train.save_every": every})
    online_finetune.train(ref_cfg)
    cfg = rl_cfg("k", **{"train.iterations": iterations, "train.save_every": every})
    root = str(Path(__file__).resolve().parents[2])  # this checkout, whatever the venv installed
    env = {**os.environ, "KILL_AT": str(kill_at), "PYTHONPATH": root}
    proc = subprocess.run(
        [sys.executable, "-c", RL_WRAPPER, *_rl_argv(cfg)],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-2000:]
    latest = json.loads((tmp_path / "k" / "checkpoints" / LATEST).read_text())
    assert kill_at - every <= latest["step"] < kill_at  # at most one checkpoint interval lost
    summary = online_finetune.train(rl_cfg("k", **{"train.iterations": iterations, "run.resume": True}))
    assert summary["iterations"] == iterations
    got = _rl_weights(common.resolve_checkpoint(tmp_path / "k", prefer=LATEST))
    want = _rl_weights(common.resolve_checkpoint(tmp_path / "ref", prefer=LATEST))
    assert got.keys() == want.keys()
    differ = [k for k in want if not torch.equal(got[k], want[k])]
    assert not differ, f"{len(differ)} of {len(want)} tensors differ, e.g. {differ[:3]}"
    assert summary["after"] == json.loads((tmp_path / "ref" / "summary.json").read_text())["after"]


# One torchrun rank of offline_bc: writes its pid at start, its optimizer steps and exit status at exit.
DDP_WRAPPER = """
import os, sys, time, torch
from stemvla import training as common
from stemvla.recipes import offline_bc
out, rank, count = sys.argv[1], os.environ["RANK"], [0]
step = torch.optim.AdamW.step
def counted(self, *a, **k):
    result = step(self, *a, **k)
    count[0] += 1
    time.sleep(0.2)  # time to send the signal while both ranks train
    return result
torch.optim.AdamW.step = counted
open(f"{out}/pid{rank}", "w").write(str(os.getpid()))
try:
    common.run_cli(offline_bc.main, sys.argv[2:])
except SystemExit as exc:
    open(f"{out}/exit{rank}", "w").write(f"{exc.code} {count[0]}")
    raise
"""


def test_sigterm_to_both_torchrun_ranks_stops_them_at_one_step_with_one_checkpoint(tmp_path) -> None:
    """offline_bc under ``torchrun --nproc-per-node 2`` (gloo, CPU): SIGTERM to each rank; both exit 143
    after the same number of optimizer steps, and rank 0's checkpoint holds exactly that step."""
    script = tmp_path / "rank.py"
    script.write_text(DDP_WRAPPER)
    argv = [
        "quick", "data.source=synthetic", "final_eval=false", "log.progress=false", "data.cache_features=false",
        "optim.max_steps=500", "optim.batch_size=4", "checkpoint_every=3", "val_every=1000", "device=cpu",
        "threads=1", f"out_dir={tmp_path}", "run_name=ddp",
    ]  # fmt: skip
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2"]
    root = str(Path(__file__).resolve().parents[2])
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONWARNINGS": "ignore", "PYTHONPATH": root}
    proc = subprocess.Popen(
        [*cmd, str(script), str(tmp_path), *argv], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        text=True, start_new_session=True,
    )  # fmt: skip
    latest = tmp_path / "ddp" / "checkpoints" / LATEST
    try:
        deadline = time.time() + 240
        while not latest.exists() and proc.poll() is None and time.time() < deadline:
            time.sleep(0.1)
        assert latest.exists(), proc.communicate(timeout=60)[1][-3000:]
        for rank in (0, 1):
            os.kill(int((tmp_path / f"pid{rank}").read_text()), signal.SIGTERM)
        _, err = proc.communicate(timeout=600)
    except BaseException:
        os.killpg(proc.pid, signal.SIGKILL)  # torchrun and both ranks: no orphans left behind
        proc.communicate()
        raise
    codes = [(tmp_path / f"exit{rank}").read_text().split() for rank in (0, 1)]
    assert [c[0] for c in codes] == ["143", "143"], err[-3000:]
    assert codes[0][1] == codes[1][1], codes  # the stop request is all-reduced: the same last step
    assert proc.returncode != 0
    ckpt = common.resolve_checkpoint(tmp_path / "ddp", prefer=LATEST)
    assert json.loads((ckpt / TRAINER_FILE).read_text())["step"] == int(codes[0][1])
    assert json.loads(latest.read_text())["step"] == int(codes[0][1])
