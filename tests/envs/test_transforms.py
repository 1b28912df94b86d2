"""Transforms and chunk executors on torchrl's ToyVLAEnv (fast, no simulator)."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.envs import (
    Compose,
    InitTracker,
    SerialEnv,
    StepCounter,
    ToyVLAEnv,
    TransformedEnv,
    check_env_specs,
)

from stemvla import keys
from stemvla._checks import StemVLAInputError
from stemvla.envs.chunking import ChunkPrefix, macro_step, receding_horizon
from stemvla.envs.transforms import (
    DatasetStateTransform,
    FeatureHistoryEncoder,
    GripperAction,
    HistoryMask,
    ResetModuleTransform,
    feature_history,
    frame_history,
)
from stemvla.robot_state import env_state_to_dataset_state

IMG = (3, 8, 8)


def toy(**kw) -> ToyVLAEnv:
    return ToyVLAEnv(action_dim=7, state_dim=7, image_shape=IMG, **kw)


class CountingConv(torch.nn.Module):
    """A small conv per-frame encoder: uint8 ``[...,3,8,8]`` -> ``[...,4,5]``; counts its calls."""

    def __init__(self) -> None:
        super().__init__()
        torch.manual_seed(0)
        self.conv = torch.nn.Conv2d(3, 5, kernel_size=4, stride=4)
        self.calls = 0

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        self.calls += 1
        lead = frames.shape[:-3]
        x = self.conv(frames.reshape(-1, *frames.shape[-3:]).float() / 255.0)
        return x.flatten(-2).transpose(-1, -2).reshape(*lead, 4, 5)


# --- state -----------------------------------------------------------------------------------------


def test_dataset_state_values():
    half = math.sqrt(0.5)
    s9 = torch.tensor([0.1, 0.2, 0.3, 0.0, 0.0, half, half, 0.04, -0.04])  # 90 degrees about z
    out = DatasetStateTransform()._call(TensorDict({keys.STATE: s9}))[keys.STATE]
    torch.testing.assert_close(out, torch.tensor([0.1, 0.2, 0.3, 0.0, 0.0, math.pi / 2, 0.04, -0.04]))
    torch.testing.assert_close(out, env_state_to_dataset_state(s9))


def test_dataset_state_env_spec():
    env = TransformedEnv(ToyVLAEnv(action_dim=7, state_dim=9, image_shape=IMG), DatasetStateTransform())
    assert env.observation_spec[keys.STATE].shape == (8,)
    check_env_specs(env)
    assert env.reset()[keys.STATE].shape == (8,)


def test_dataset_state_rejects_wrong_dim():
    with pytest.raises(StemVLAInputError, match=r"'observation', 'state'.*\[\.\.\., 9\]"):
        TransformedEnv(toy(), DatasetStateTransform()).observation_spec  # noqa: B018
    with pytest.raises(StemVLAInputError, match="state"):
        DatasetStateTransform()._call(TensorDict({keys.STATE: torch.zeros(7)}))


# --- frame history and mask ------------------------------------------------------------------------


def test_frame_history_start_padding_and_shift():
    env = TransformedEnv(toy(), Compose(*frame_history(4)))
    check_env_specs(env)
    td = env.reset()
    hist = td[keys.HISTORY_IMAGE]
    assert hist.shape == (4, *IMG) and hist.dtype == torch.uint8
    assert td[keys.HISTORY_MASK].tolist() == [False, False, False, True]
    assert (hist == td[keys.IMAGE]).all()  # padding repeats the first frame
    roll = env.rollout(5)
    nxt = roll["next"]
    assert nxt[keys.HISTORY_MASK].tolist() == [
        [False, False, True, True],
        [False, True, True, True],
        [True, True, True, True],
        [True, True, True, True],
        [True, True, True, True],
    ]
    frames = torch.cat([roll[keys.IMAGE][:1], nxt[keys.IMAGE]])  # frames 0..5
    for t in range(5):
        idx = [max(0, t + 1 - 3 + i) for i in range(4)]
        assert (nxt[keys.HISTORY_IMAGE][t] == frames[idx]).all()


def test_history_mask_across_partial_reset():
    env = TransformedEnv(SerialEnv(2, toy), Compose(*frame_history(3)))
    check_env_specs(env)
    td = env.reset()
    for _ in range(2):
        td = env.step(env.rand_action(td))["next"]
    assert td[keys.HISTORY_MASK].all()
    td["_reset"] = torch.tensor([[True], [False]])
    td = env.reset(td)
    assert td[keys.HISTORY_MASK].tolist() == [[False, False, True], [True, True, True]]
    assert (td[keys.HISTORY_IMAGE][0] == td[keys.IMAGE][0]).all()
    assert not (td[keys.HISTORY_IMAGE][1] == td[keys.IMAGE][1]).all()


def test_history_mask_needs_step_counter():
    with pytest.raises(StemVLAInputError, match="StepCounter"):
        TransformedEnv(toy(), HistoryMask(3)).observation_spec  # noqa: B018


# --- feature cache --------------------------------------------------------------------------------


@pytest.mark.parametrize("history", [2, 5])
def test_feature_history_one_encoder_pass_per_step(history):
    enc = CountingConv()
    env = TransformedEnv(toy(), Compose(*frame_history(history), *feature_history(enc, history)))
    assert env.observation_spec[keys.HISTORY_GEOMETRY].shape == (history, 4, 5)
    enc.calls = 0
    roll = env.rollout(6)
    assert enc.calls == 1 + 6  # one reset + one per step, whatever the history length
    geo = roll["next"][keys.HISTORY_GEOMETRY]
    with torch.no_grad():
        expected = enc(roll["next"][keys.HISTORY_IMAGE])  # the encoder on the raw frame history
    torch.testing.assert_close(geo, expected)
    torch.testing.assert_close(roll[keys.HISTORY_GEOMETRY][0], enc(roll[keys.HISTORY_IMAGE][0]))
    assert not geo.requires_grad


def test_feature_history_batched_specs_and_tensordict_module():
    enc = CountingConv()
    module = TensorDictModule(enc, in_keys=[keys.IMAGE], out_keys=[("observation", "geometry")])
    env = TransformedEnv(SerialEnv(2, toy), Compose(*frame_history(3), *feature_history(module, 3)))
    check_env_specs(env)
    td = env.rollout(3)
    assert td["next", "history", "geometry"].shape == (2, 3, 3, 4, 5)
    assert td["next", "observation", "geometry"].shape == (2, 3, 4, 5)  # the current frame's features


def test_feature_encoder_must_read_the_current_frame():
    module = TensorDictModule(CountingConv(), in_keys=[keys.HISTORY_IMAGE], out_keys=[keys.HISTORY_GEOMETRY])
    with pytest.raises(StemVLAInputError, match="current frame"):
        FeatureHistoryEncoder(module)


def test_reset_module_transform_writes_on_reset():
    def add_spec(spec):
        spec["doubled"] = spec[keys.STATE].clone()
        return spec

    module = TensorDictModule(lambda s: s * 2, in_keys=[keys.STATE], out_keys=["doubled"])
    env = TransformedEnv(toy(), ResetModuleTransform(module=module, observation_spec_transform=add_spec))
    td = env.reset()
    torch.testing.assert_close(td["doubled"], td[keys.STATE] * 2)
    check_env_specs(env)


# --- gripper and chunk execution ------------------------------------------------------------------


class ChunkPolicy(torch.nn.Module):
    """Chunk ``[n,7]`` whose first dim encodes (call id, index) and whose gripper value is 0.3."""

    def __init__(self, n: int = 8) -> None:
        super().__init__()
        self.n = n
        self.calls = 0

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        self.calls += 1
        chunk = torch.zeros(*state.shape[:-1], self.n, 7)
        chunk[..., 0] = (self.calls * 10 + torch.arange(self.n)) / 100.0
        chunk[..., -1] = 0.3
        return chunk


def chunk_module(policy: ChunkPolicy) -> TensorDictModule:
    return TensorDictModule(policy, in_keys=[keys.STATE], out_keys=[keys.ACTION_CHUNK])


def test_gripper_action_snaps():
    t = GripperAction()
    act = torch.tensor([[0.5, 0, 0, 0, 0, 0, 0.2], [0.5, 0, 0, 0, 0, 0, -0.01], [0, 0, 0, 0, 0, 0, 0.0]])
    out = t._inv_call(TensorDict({keys.ACTION: act}, [3]))[keys.ACTION]
    assert out[:, -1].tolist() == [1.0, -1.0, -1.0]
    assert (out[:, :-1] == act[:, :-1]).all()


@pytest.mark.parametrize("replan", [1, 3, 8])
def test_receding_horizon_executes_first_k_actions(replan):
    policy = ChunkPolicy()
    env = TransformedEnv(toy(), Compose(InitTracker(), GripperAction()))  # echo: state = last action
    roll = env.rollout(7, receding_horizon(chunk_module(policy), replan_interval=replan, chunk_size=8))
    executed = roll["next", keys.STATE]
    expected = [(t // replan + 1) * 10 + t % replan for t in range(7)]
    assert (executed[:, 0] * 100).round().long().tolist() == expected
    assert policy.calls == math.ceil(7 / replan)
    assert executed[:, -1].tolist() == [1.0] * 7  # 0.3 snapped to close


def test_receding_horizon_replans_at_episode_start():
    policy = ChunkPolicy()
    env = TransformedEnv(toy(), Compose(InitTracker(), StepCounter(max_steps=2)))
    exe = receding_horizon(chunk_module(policy), replan_interval=4, chunk_size=8)
    roll = env.rollout(4, exe, break_when_any_done=False)
    assert (roll["next", keys.STATE][:, 0] * 100).round().long().tolist() == [10, 11, 20, 21]


def test_receding_horizon_batched():
    policy = ChunkPolicy()
    env = TransformedEnv(SerialEnv(2, toy), InitTracker())
    roll = env.rollout(4, receding_horizon(chunk_module(policy), replan_interval=2))
    assert roll["action"].shape == (2, 4, 7)
    assert policy.calls == 2


def test_receding_horizon_validates():
    with pytest.raises(ValueError, match="replan_interval"):
        receding_horizon(chunk_module(ChunkPolicy()), replan_interval=9, chunk_size=8)
    with pytest.raises(ValueError, match="must write"):
        receding_horizon(TensorDictModule(lambda s: s, [keys.STATE], ["action"]), replan_interval=1)


def test_macro_step_executes_chunk_and_sums_reward():
    policy = ChunkPolicy(n=4)
    env = TransformedEnv(toy(), Compose(StepCounter(), GripperAction(), macro_step()))
    assert keys.ACTION_CHUNK in env.full_action_spec.keys(True, True)
    check_env_specs(env)
    td = chunk_module(policy)(env.reset())
    out = env.step(td)["next"]
    assert out[keys.STEP_COUNT].item() == 4
    assert (out[keys.STATE][0] * 100).round().item() == 13  # the last action of the chunk ran last
    chunk = td[keys.ACTION_CHUNK].clone()
    chunk[:, -1] = 1.0  # what GripperAction sent
    torch.testing.assert_close(out["reward"], -chunk.norm(dim=-1).sum().reshape(1))


def test_chunk_prefix_makes_the_macro_step_run_only_the_prefix():
    from tensordict.nn import TensorDictSequential

    policy = ChunkPolicy(n=8)
    env = TransformedEnv(toy(), Compose(StepCounter(), macro_step()))
    out = env.step(TensorDictSequential(chunk_module(policy), ChunkPrefix(3))(env.reset()))["next"]
    assert out[keys.STEP_COUNT].item() == 3
    assert (out[keys.STATE][0] * 100).round().item() == 12  # the third action of the chunk ran last
    with pytest.raises(ValueError, match="fewer than num_steps=9"):
        ChunkPrefix(9)(chunk_module(policy)(env.reset()))
    with pytest.raises(KeyError, match="vla_action"):
        ChunkPrefix(2)(env.reset())
    with pytest.raises(ValueError, match="num_steps must be >= 1"):
        ChunkPrefix(0)


def test_macro_step_stops_at_done():
    policy = ChunkPolicy(n=8)
    env = TransformedEnv(
        toy(), Compose(StepCounter(max_steps=3), *frame_history(4, step_counter=False), macro_step())
    )
    roll = env.rollout(2, chunk_module(policy), break_when_any_done=False)
    assert roll["next", keys.STEP_COUNT].flatten().tolist() == [3, 3]
    assert roll["next", "done"].all()
    assert roll["next", keys.HISTORY_MASK][0].tolist() == [True] * 4  # history saw every inner frame
