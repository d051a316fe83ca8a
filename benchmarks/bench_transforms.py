"""Cost of the SRPO transforms against one torchrl GAE pass and a naive per-trajectory loop.

Run: python benchmarks/bench_transforms.py [--repeats 20] [--threads 2]

Two batches, as the two layouts the transforms accept:
  * time-major ``[64, 1000]`` with episodes of random length (done flags, no trajectory ids);
  * flat ``[65536]`` of whole trajectories of mixed lengths with ``("collector", "traj_ids")``.
Episode lengths are uniform in 1..--max-len (default 200: the ACC and highway episodes are that
short; longer episodes mean fewer trajectories and a cheaper naive loop).
For each it times, in the same process and interleaved:
  * SRPO = SelfReflectionScore + RankCreditAssignment (reward proxy, rank credit);
  * torchrl's GAE module with a 2x64 tanh MLP critic (the pass a PPO update makes anyway),
    and the GAE arithmetic alone on precomputed values (``vec_generalized_advantage_estimate``);
  * the naive loop: the same SRPO computation in torch, one trajectory at a time in Python.
Goals: SRPO <= 0.5x one GAE pass, and >= 20x faster than the naive loop.
"""
from __future__ import annotations

import argparse
import statistics
import time
from types import SimpleNamespace

import torch
from tensordict import TensorDict
from torchrl.modules import MLP, ValueOperator
from torchrl.objectives.value import GAE
from torchrl.objectives.value.functional import vec_generalized_advantage_estimate

from torchrl_srpo import RankCreditAssignment, SelfReflectionScore
from torchrl_srpo.transforms import segment_batch

GAMMA, LMBDA, OBS_DIM = 0.99, 0.95, 4


def random_episode_ends(num_steps: int, max_len: int, generator: torch.Generator) -> torch.Tensor:
    lengths = torch.randint(1, max_len + 1, (num_steps,), generator=generator)
    ends = torch.cumsum(lengths, 0) - 1
    done = torch.zeros(num_steps, dtype=torch.bool)
    done[ends[ends < num_steps]] = True
    done[-1] = True
    return done


def make_batch(shape: tuple[int, ...], with_traj_ids: bool, max_len: int, seed: int = 0) -> TensorDict:
    gen = torch.Generator().manual_seed(seed)
    num_steps = int(torch.tensor(shape).prod())
    done = torch.stack([random_episode_ends(shape[-1], max_len, gen) for _ in range(num_steps // shape[-1])])
    done = done.reshape(*shape, 1)
    data = {
        "observation": torch.randn(*shape, OBS_DIM, generator=gen),
        "next": {
            "observation": torch.randn(*shape, OBS_DIM, generator=gen),
            "reward": torch.randn(*shape, 1, generator=gen).round(decimals=1),  # ties happen
            "done": done,
            "terminated": done.clone(),
        },
    }
    if with_traj_ids:
        new_traj = torch.zeros(num_steps, dtype=torch.long)
        new_traj[1:] = done.reshape(-1)[:-1].long()
        data["collector"] = {"traj_ids": torch.cumsum(new_traj, 0).reshape(shape)}
    return TensorDict(data, batch_size=shape)


def srpo_pipeline(reference):
    score = SelfReflectionScore(reference, gamma=GAMMA, track_open_trajectories=False)
    credit = RankCreditAssignment(lam=1.0)
    return lambda td: credit(score(td))


def naive_srpo(td: TensorDict, reference) -> torch.Tensor:
    """What one writes without segment ops: torch per trajectory, a Python loop over trajectories."""
    rewards = td["next", "reward"].reshape(-1)
    done = td["next", "done"].reshape(-1).clone()
    time_len = td.batch_size[-1]
    shaped = rewards.clone()
    row_starts = range(0, rewards.numel(), time_len)
    for row_start in row_starts:
        start = row_start
        ends = (done[row_start : row_start + time_len].nonzero().squeeze(-1) + row_start).tolist()
        for end in ends:  # steps after the row's last done belong to an open trajectory: unshaped
            r = rewards[start : end + 1]
            T = r.numel()
            ret = (r * GAMMA ** torch.arange(T, dtype=r.dtype)).sum()
            g = ((ret - reference.j_ref) / (reference.sigma_j + 1e-8)).clamp(-2.0, 2.0)
            _, inverse, counts = torch.unique(r, return_inverse=True, return_counts=True)
            ranks = (torch.cumsum(counts, 0) - (counts - 1) / 2)[inverse]
            rho = ranks if g > 0 else (T - ranks + 1)
            w = rho / rho.sum() if g != 0 else torch.full((T,), 1.0 / T)
            shaped[start : end + 1] = r + g * w
            start = end + 1
    return shaped


def timeit(fn, repeats: int) -> float:
    fn()  # warm-up
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - t0)
    return statistics.median(samples)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--naive-repeats", type=int, default=2)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (1: robust on a shared machine)")
    parser.add_argument("--max-len", type=int, default=200, help="episode lengths are uniform in 1..max_len")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    reference = SimpleNamespace(j_ref=0.0, sigma_j=1.0)
    critic = ValueOperator(MLP(in_features=OBS_DIM, out_features=1, num_cells=[64, 64], activation_class=torch.nn.Tanh), ["observation"])
    gae = GAE(gamma=GAMMA, lmbda=LMBDA, value_network=critic)
    srpo = srpo_pipeline(reference)

    print(
        f"torch {torch.__version__}, threads={torch.get_num_threads()}, repeats={args.repeats} (median), "
        f"episode lengths 1..{args.max_len}"
    )
    header = f"{'batch':>22} {'SRPO ms':>9} {'GAE ms':>9} {'GAE-math ms':>12} {'naive ms':>10} {'SRPO/GAE':>9} {'naive/SRPO':>11}"
    print(header)
    for name, shape, ids in (("[64, 1000] time-major", (64, 1000), False), ("[65536] flat, traj_ids", (65536,), True)):
        batch = make_batch(shape, ids, args.max_len)
        segments = segment_batch(batch)
        with torch.no_grad():
            values = critic(batch.select("observation").clone())["state_value"]
            next_values = critic(batch["next"].select("observation").clone())["state_value"]
        time_dim = -2
        t_srpo = timeit(lambda: srpo(batch.clone(False)), args.repeats)
        with torch.no_grad():
            t_gae = timeit(lambda: gae(batch.clone(False)), args.repeats)
            t_gae_math = timeit(
                lambda: vec_generalized_advantage_estimate(
                    GAMMA, LMBDA, values, next_values, batch["next", "reward"], batch["next", "done"],
                    batch["next", "terminated"], time_dim=time_dim,
                ),
                args.repeats,
            )
        t_naive = timeit(lambda: naive_srpo(batch, reference), args.naive_repeats)
        # the naive loop and the transforms agree
        shaped = srpo(batch.clone(False))["next", "shaped_reward"].reshape(-1)
        naive = naive_srpo(batch, reference)
        assert torch.allclose(shaped, naive, atol=1e-4), "naive loop and transforms disagree"
        print(
            f"{name:>22} {1e3 * t_srpo:9.2f} {1e3 * t_gae:9.2f} {1e3 * t_gae_math:12.2f} {1e3 * t_naive:10.1f} "
            f"{t_srpo / t_gae:9.3f} {t_naive / t_srpo:11.0f}   ({segments.num_segments} trajectories)"
        )
    print("goals: SRPO/GAE <= 0.5 and naive/SRPO >= 20")


if __name__ == "__main__":
    main()
