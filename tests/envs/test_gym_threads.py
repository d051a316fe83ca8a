"""Closing TorchRL's batched envs keeps torch's thread count (envs/gym.py close_env, torch_threads)."""
from __future__ import annotations

import torch
import torchrl
from tensordict.nn import TensorDictModule

from torchrl_srpo.envs.gym import GymTaskConfig, close_env, make_gym_env, torch_threads
from torchrl_srpo.eval.gym import evaluate_gym

PENDULUM = GymTaskConfig(id="Pendulum-v1")


def test_a_serial_env_closed_through_close_env_leaves_the_thread_count(monkeypatch):
    # torchrl raises the count to min(its start-up count, now + workers) on close: a start-up count
    # above 1 (any machine with several cores and no OMP_NUM_THREADS) shows it
    monkeypatch.setattr(torchrl, "_THREAD_POOL_INIT", 8)
    with torch_threads(1):
        plain = make_gym_env(PENDULUM, num_envs=2, seed=0)
        plain.rollout(2)
        plain.close()
        assert torch.get_num_threads() == 3  # what close_env guards against: 1 + 2 workers
        torch.set_num_threads(1)
        env = make_gym_env(PENDULUM, num_envs=2, seed=0)
        env.rollout(2)
        close_env(env)
        assert torch.get_num_threads() == 1
        actor = TensorDictModule(lambda obs: torch.zeros(*obs.shape[:-1], 1), ["observation"], ["action"])
        evaluate_gym(actor, PENDULUM, episodes=2, seed=0)  # the learning curve's evaluation: training goes on
        assert torch.get_num_threads() == 1


def test_torch_threads_puts_the_count_back_however_the_block_ends():
    before = torch.get_num_threads()
    try:
        with torch_threads(before + 1):
            assert torch.get_num_threads() == before + 1
            raise KeyError("stop")
    except KeyError:
        pass
    assert torch.get_num_threads() == before
    with torch_threads(None):
        assert torch.get_num_threads() == before
