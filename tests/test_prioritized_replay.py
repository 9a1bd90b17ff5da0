"""Prioritised replay (buffer.prioritized=true): the sampler draws in proportion to
priority^alpha with importance weights, new transitions come in at the largest priority,
its state survives a checkpoint, a transition's priority is the largest TD error of its live
egos, and DQN and SAC train with it on real SUMO (priorities then follow the TD errors)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from marl_drive.collectors import update_priorities
from marl_drive.collectors.prioritized import ProportionalSampler
from marl_drive.train import train_from_config
from marl_drive.train.common import find_checkpoint
from test_train_algorithms import fast_config


def buffer_of(n: int, **kwargs) -> TensorDictReplayBuffer:
    buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(n), batch_size=4000, sampler=ProportionalSampler(n, **kwargs)
    )
    buffer.extend(TensorDict({"x": torch.arange(n)}, batch_size=[n]))
    return buffer


def test_draws_follow_the_priorities_with_importance_weights():
    buffer = buffer_of(3, alpha=1.0, beta=0.5)
    buffer.sampler.update_priority(torch.tensor([0, 1, 2]), torch.tensor([1.0, 0.0, 3.0]))
    sample = buffer.sample()
    share = np.bincount(sample["index"].numpy(), minlength=3) / len(sample)
    assert abs(share[0] - 0.25) < 0.03 and share[1] < 0.001 and abs(share[2] - 0.75) < 0.03, share
    assert torch.equal(sample["x"], sample["index"])  # the rows drawn are the slots named
    # importance (N P(i))^-beta over the largest: slot 0 (P 1/4) against slot 2 (P 3/4)
    w = {int(i): float(v) for i, v in zip(sample["index"], sample["priority_weight"], strict=True)}
    assert w[0] == pytest.approx(1.0) and w[2] == pytest.approx(3.0**-0.5, rel=1e-4)


def test_alpha_zero_draws_uniformly_and_new_transitions_get_the_largest_priority():
    uniform = buffer_of(4, alpha=0.0)
    uniform.sampler.update_priority(torch.tensor([0, 1]), torch.tensor([100.0, 0.0]))
    share = np.bincount(uniform.sample()["index"].numpy(), minlength=4) / 4000
    assert np.abs(share - 0.25).max() < 0.04, share
    buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(8), batch_size=4000, sampler=ProportionalSampler(8, alpha=1.0)
    )
    buffer.extend(TensorDict({"x": torch.arange(2)}, batch_size=[2]))
    buffer.sampler.update_priority(torch.tensor([0, 1]), torch.tensor([5.0, 1.0]))
    buffer.extend(TensorDict({"x": torch.arange(2, 4)}, batch_size=[2]))  # slots 2 and 3 at priority 5
    share = np.bincount(buffer.sample()["index"].numpy(), minlength=4) / 4000
    assert abs(share[2] - 5 / 16) < 0.03 and abs(share[3] - 5 / 16) < 0.03 and abs(share[1] - 1 / 16) < 0.02, share


def test_state_dict_restores_priorities_and_draws():
    first = buffer_of(5, alpha=1.0, seed=3)
    first.sampler.update_priority(torch.arange(5), torch.tensor([1.0, 2.0, 3.0, 4.0, 9.0]))
    first.sample()
    second = buffer_of(5, alpha=1.0, seed=99)
    second.load_state_dict(first.state_dict())
    assert torch.equal(first.sample()["index"], second.sample()["index"])
    with pytest.raises(ValueError, match="resume with the same buffer size"):
        buffer_of(6).sampler.load_state_dict(first.sampler.state_dict())
    with pytest.raises(ValueError, match="2 slots but 3 priorities"):
        first.sampler.update_priority(torch.tensor([0, 1]), torch.ones(3))
    with pytest.raises(ValueError, match="a TD error is not finite"):
        first.sampler.update_priority(torch.tensor([0, 1]), torch.tensor([1.0, float("nan")]))
    uniform = TensorDictReplayBuffer(storage=LazyTensorStorage(5), batch_size=2)
    with pytest.raises(ValueError, match="resume it with buffer.prioritized=false"):
        first.sampler.load_state_dict(uniform.sampler.state_dict())


def test_a_transitions_priority_is_its_largest_live_td_error():
    buffer = buffer_of(3, alpha=1.0)
    sample = TensorDict(
        {
            "index": torch.tensor([0, 1, 2]),
            "td_error": torch.tensor([[[1.0], [7.0]], [[-4.0], [float("nan")]], [[float("inf")], [3.0]]]),
            "agents": {"mask": torch.tensor([[True, True], [True, False], [False, True]])},
        },
        batch_size=[3],
    )
    update_priorities(buffer, sample)
    # masked egos count for nothing, not even a non-finite error (ego 1 of row 1, ego 0 of row 2)
    assert buffer.sampler._weights[:3] == pytest.approx([7.0, 4.0, 3.0], rel=1e-5)
    sample.set("td_error", torch.tensor([[[16.0], [1.0]], [[4.0], [0.0]], [[0.0], [25.0]]]))
    update_priorities(buffer, sample, squared=True)  # DQN's errors are squared
    assert buffer.sampler._weights[:3] == pytest.approx([4.0, 2.0, 5.0], rel=1e-5)
    uniform = TensorDictReplayBuffer(storage=LazyTensorStorage(3), batch_size=2)
    update_priorities(uniform, sample)  # nothing to do, no error


@pytest.mark.parametrize("algo", ["dqn", "sac"])
def test_training_with_prioritised_replay_moves_the_priorities_and_resumes(tmp_path, algo):
    run = Path(train_from_config(fast_config(tmp_path, algo, "env.n_agents=2", "buffer.prioritized=true"))["run_dir"])
    saved = torch.load(find_checkpoint(run), weights_only=False)
    sampler = saved["buffer"]["_sampler"]
    weights = sampler["weights"][:32]  # 32 transitions stored, 4 updates of 8 made
    assert (weights > 0).all()
    assert len(torch.unique(weights)) > 8, "the updates did not give the sampled transitions their TD errors"
    resumed = train_from_config(
        fast_config(
            tmp_path, algo, "env.n_agents=2", "buffer.prioritized=true", f"resume={run}", "collector.total_frames=48"
        )
    )
    assert resumed["counters"].frames == 48
    last = torch.load(find_checkpoint(run), weights_only=False)["buffer"]["_sampler"]["weights"]
    assert (last[:48] > 0).all() and (last[48:] == 0).all()  # the resumed buffer kept the first 32
