"""Milliseconds per gradient step: our PPO and SAC updates against plain-torch updates.

For each algorithm, one process builds the networks and a batch exactly as the recipe does
(``torchrl_srpo/training/configs/ppo_srpo.yaml``, ``torchrl_srpo/training/configs/sac.yaml``), then times, interleaved and
repeated (median):

- **ours**: :func:`~torchrl_srpo.training.builders.ppo_epochs` (after GAE) with the stock ``ClipPPOLoss``
  (``make_ppo_loss``), and :func:`~torchrl_srpo.training.builders.sac_update` with the stock
  ``SACLoss`` (``make_sac_loss``), sampling from the recipe's replay buffer; the optimizer as the
  recipes build it (Adam, ``fused=True``);
- **plain torch**: the same update written directly on tensors (CleanRL-style): copies of the
  same networks, the same Adam, the same loss terms (TanhNormal log-prob through ``atanh``, the
  one-sample Monte-Carlo entropy, smooth-L1 value loss, advantage normalisation per minibatch;
  SAC v2 with twin Q, learned temperature and the soft target update), the same gradient clip,
  and the same logged terms (PPO: also the KL estimate and the clip fraction, as CleanRL);
  hyperparameters are read once as plain floats, as CleanRL's ``args``
  (``tests/training/test_updates.py`` checks that the plain PPO loss gives ``ClipPPOLoss``'s terms and
  gradients);
- **before**: the straightforward update, for the record: PPO with a host sync of
  every loss term at every step, TensorDict indexing of the whole batch per minibatch and a
  functional ``ClipPPOLoss``; SAC with ``vmap``'d twin critics; both with Adam and
  ``clip_grad_norm_`` without ``fused``/``foreach``.

With ``--compile``, ours and the plain update also run with the loss ``torch.compile``'d
(:func:`~torchrl_srpo.training.builders.maybe_compile`; the plain loss function likewise), and
the compile time is reported. One PPO update = GAE + ``epochs`` x (``3,200 / 256``) = 120
steps on a 3,200-step batch; one SAC timing = ``--sac-steps`` steps of 1,024 transitions.

Usage::

    python benchmarks/bench_updates.py                     # eager, 1 torch thread (~1 min)
    python benchmarks/bench_updates.py --compile           # + compiled (adds ~2 min of compiling)
    python benchmarks/bench_updates.py --threads 1 2       # each variant at 1 and at 2 threads
    python benchmarks/bench_updates.py --quick             # smoke run
"""
from __future__ import annotations

import argparse
import copy
import math
import os
import platform
import statistics
import time
from pathlib import Path
from typing import Callable

import torch
import torch.nn.functional as F
from torchrl.objectives import ClipPPOLoss, SACLoss, SoftUpdate
from torchrl.objectives.value.functional import vec_generalized_advantage_estimate

from torchrl_srpo.training import builders, updates
from torchrl_srpo.training.config import PPOTrainConfig, SACTrainConfig, load_config
from torchrl_srpo.training.registry import CONFIGS_DIR

CONFIGS = CONFIGS_DIR
GOAL_RATIO = 1.3  # our step <= 1.3x the plain-torch step, eager
EPS = torch.finfo(torch.float32).resolution  # torchrl's safe atanh clamp
LOG_2PI = math.log(2 * math.pi)


def _tanh_normal_log_prob(pre: torch.Tensor, loc: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """log-density of ``tanh(pre)`` under TanhNormal(loc, scale) on [-1, 1], summed over the action."""
    normal = -((pre - loc) ** 2) / (2 * scale**2) - scale.log() - 0.5 * LOG_2PI
    log_det = 2 * (math.log(2.0) - pre - F.softplus(-2 * pre))  # log |d tanh / d pre|
    return (normal - log_det).sum(-1)


# ------------------------------------------------------------------------------------------- PPO
class PlainPPO:
    """Clipped PPO on plain tensors with copies of our actor's and critic's networks."""

    def __init__(self, actor, critic, data, cfg, compile: bool = False) -> None:
        self.policy = copy.deepcopy(actor.module[0].module)  # observation -> (loc, scale)
        self.value = copy.deepcopy(critic.module)
        self.params = [*self.policy.parameters(), *self.value.parameters()]
        self.optimizer = torch.optim.Adam(self.params, lr=cfg.lr, fused=True)
        self.cfg, self.data = cfg, data
        # plain floats, read once (a CleanRL-style ``args``): a config node's attribute costs ~10 us
        self.clip_bounds = (math.log1p(-cfg.clip_epsilon), math.log1p(cfg.clip_epsilon))
        self.entropy_coef, self.critic_coef = float(cfg.entropy_coef), float(cfg.critic_coef)
        self.max_grad_norm = float(cfg.max_grad_norm)
        self.loss = torch.compile(self._loss) if compile else self._loss

    def _loss(self, obs, action, old_log_prob, advantage, target):
        loc, scale = self.policy(obs)
        log_prob = _tanh_normal_log_prob(action.clamp(-1 + EPS, 1 - EPS).atanh(), loc, scale)
        advantage = (advantage - advantage.mean()) / advantage.std().clamp_min(EPS)
        log_weight = (log_prob - old_log_prob).unsqueeze(-1)
        clipped = log_weight.clamp(*self.clip_bounds)
        loss_objective = -torch.minimum(log_weight.exp() * advantage, clipped.exp() * advantage).mean()
        sample = loc + scale * torch.randn_like(loc)  # one-sample entropy estimate, as ClipPPOLoss
        entropy = -_tanh_normal_log_prob(sample, loc, scale).mean()
        loss_entropy = -self.entropy_coef * entropy
        loss_critic = self.critic_coef * F.smooth_l1_loss(self.value(obs), target)
        total = loss_objective + loss_critic + loss_entropy
        with torch.no_grad():  # the two diagnostics ours logs (CleanRL computes them too)
            kl_approx = -log_weight.mean()
            clip_fraction = (clipped != log_weight).float().mean()
        terms = [loss_objective, loss_critic, loss_entropy, entropy, kl_approx, clip_fraction]
        return total, torch.stack(terms).detach()

    def update(self) -> int:
        cfg, data = self.cfg, self.data
        with torch.no_grad():
            value = self.value(data["observation"])
            next_value = self.value(data["next", "observation"])
            advantage, target = vec_generalized_advantage_estimate(
                cfg.gamma, cfg.gae_lambda, value, next_value, data["next", "reward"],
                data["next", "done"], data["next", "terminated"],
            )
        columns = [data["observation"], data["action"], data["action_log_prob"], advantage, target]
        columns = [column.reshape(-1, *column.shape[2:]) for column in columns]
        n, minibatch = columns[0].shape[0], cfg.minibatch_size
        history = []
        for _ in range(cfg.epochs):
            permutation = torch.randperm(n)
            shuffled = [column[permutation] for column in columns]
            for start in range(0, n - minibatch + 1, minibatch):
                total, terms = self.loss(*(column[start : start + minibatch] for column in shuffled))
                self.optimizer.zero_grad(set_to_none=True)
                total.backward()
                torch.nn.utils.clip_grad_norm_(self.params, self.max_grad_norm, foreach=True)
                self.optimizer.step()
                history.append(terms)
        torch.stack(history).mean(0).tolist()
        return len(history)


def before_ppo_update(loss, optimizer, data, ppo_cfg) -> int:
    """GAE and ``builders.ppo_epochs`` in their straightforward form (with a functional ``ClipPPOLoss``)."""
    with torch.no_grad():
        loss.value_estimator(data, params=loss.critic_network_params, target_params=loss.target_critic_network_params)
    flat = data.reshape(-1)
    num_steps, minibatch = flat.numel(), ppo_cfg.minibatch_size
    params = list(loss.parameters())
    totals, count = {}, 0
    for _ in range(ppo_cfg.epochs):
        permutation = torch.randperm(num_steps)
        for start in range(0, num_steps - minibatch + 1, minibatch):
            terms = loss(flat[permutation[start : start + minibatch]])
            total = terms["loss_objective"] + terms["loss_critic"] + terms["loss_entropy"]
            optimizer.zero_grad(set_to_none=True)
            total.backward()
            torch.nn.utils.clip_grad_norm_(params, ppo_cfg.max_grad_norm)
            optimizer.step()
            for key in updates.PPO_LOGGED_TERMS:
                totals[key] = totals.get(key, 0.0) + float(terms[key].detach().mean())
            count += 1
    return count


def ppo_variants(args) -> dict[str, Callable[[], int]]:
    """The PPO updates to time: name -> ``update()`` returning its gradient-step count."""
    cfg = load_config(PPOTrainConfig, CONFIGS / "ppo_srpo.yaml", ["collector.total_frames=3200"])
    torch.manual_seed(0)
    env = builders.make_env(cfg.env, seed=0)
    actor, critic = builders.make_ppo_actor_critic(env, cfg.ppo)
    collector = builders.make_collector(env, actor, cfg.collector, cfg.env, "cpu")
    data = next(iter(collector))
    collector.shutdown()

    def ours(compile: bool):
        a, c = copy.deepcopy(actor), copy.deepcopy(critic)
        loss = builders.make_ppo_loss(a, c, cfg.ppo)
        optimizer = torch.optim.Adam(loss.parameters(), lr=cfg.ppo.lr, fused=True)
        train_loss = builders.maybe_compile(loss, compile)
        batch = data.clone()
        steps = cfg.ppo.epochs * (batch.numel() // cfg.ppo.minibatch_size)

        def update() -> int:
            with torch.no_grad():
                loss.value_estimator(batch)
            updates.ppo_epochs(train_loss, optimizer, batch, cfg.ppo)
            return steps

        return update

    def before():
        a, c = copy.deepcopy(actor), copy.deepcopy(critic)
        loss = ClipPPOLoss(a, c, clip_epsilon=cfg.ppo.clip_epsilon, entropy_bonus=True,
                           entropy_coeff=cfg.ppo.entropy_coef, critic_coeff=cfg.ppo.critic_coef, normalize_advantage=True)
        loss.make_value_estimator(gamma=cfg.ppo.gamma, lmbda=cfg.ppo.gae_lambda)
        optimizer = torch.optim.Adam(loss.parameters(), lr=cfg.ppo.lr)
        batch = data.clone()
        return lambda: before_ppo_update(loss, optimizer, batch, cfg.ppo)

    variants = {"before": before(), "ours": ours(False), "plain torch": PlainPPO(actor, critic, data, cfg.ppo).update}
    if args.compile:
        variants["ours, compiled"] = ours(True)
        variants["plain torch, compiled"] = PlainPPO(actor, critic, data, cfg.ppo, compile=True).update
    return variants


# ------------------------------------------------------------------------------------------- SAC
class PlainSAC:
    """SAC v2 (twin Q, learned temperature, soft target update) on plain tensors."""

    def __init__(self, actor, qvalue, data, cfg, compile: bool = False) -> None:
        self.policy = copy.deepcopy(actor.module[0].module)  # observation -> (loc, scale)
        self.qnets = [copy.deepcopy(qvalue.module) for _ in range(2)]
        for net in self.qnets[1:]:  # SACLoss initialises its twin critics independently
            for layer in net.modules():
                if isinstance(layer, torch.nn.Linear):
                    layer.reset_parameters()
        self.targets = [copy.deepcopy(net).requires_grad_(False) for net in self.qnets]
        self.log_alpha = torch.nn.Parameter(torch.tensor(math.log(cfg.alpha_init)))
        self.params = [*self.policy.parameters(), *(p for net in self.qnets for p in net.parameters()), self.log_alpha]
        self.optimizer = torch.optim.Adam(self.params, lr=cfg.lr, fused=True)
        self.target_entropy = -float(data["action"].shape[-1])
        flat = data.reshape(-1)
        self.storage = [flat["observation"], flat["action"], flat["next", "reward"], flat["next", "observation"],
                        flat["next", "terminated"].float()]
        self.gamma, self.tau, self.batch_size = float(cfg.gamma), float(cfg.tau), int(cfg.batch_size)
        self.max_grad_norm = cfg.max_grad_norm
        self.loss = torch.compile(self._loss) if compile else self._loss

    def _sample_action(self, obs):
        loc, scale = self.policy(obs)
        pre = loc + scale * torch.randn_like(loc)
        return pre.tanh(), _tanh_normal_log_prob(pre, loc, scale)

    def _loss(self, obs, action, reward, next_obs, terminated):
        alpha = self.log_alpha.detach().exp()
        with torch.no_grad():
            next_action, next_log_prob = self._sample_action(next_obs)
            next_q = torch.stack([net(torch.cat([next_obs, next_action], -1)) for net in self.targets]).min(0).values
            target = reward + self.gamma * (1 - terminated) * (next_q - alpha * next_log_prob.unsqueeze(-1))
        q = torch.stack([net(torch.cat([obs, action], -1)) for net in self.qnets])
        loss_qvalue = (q - target).pow(2).squeeze(-1).sum(0).mean()
        new_action, log_prob = self._sample_action(obs)
        q_new = torch.stack([  # the critics as constants: the actor loss must not train them
            torch.func.functional_call(net, {k: v.detach() for k, v in net.named_parameters()},
                                       (torch.cat([obs, new_action], -1),))
            for net in self.qnets
        ])
        loss_actor = (alpha * log_prob - q_new.min(0).values.squeeze(-1)).mean()
        loss_alpha = -(self.log_alpha * (log_prob.detach() + self.target_entropy)).mean()
        total = loss_actor + loss_qvalue + loss_alpha
        return total, torch.stack([loss_actor, loss_qvalue, loss_alpha, alpha, -log_prob.mean()]).detach()

    def update(self, steps: int) -> int:
        history = []
        n = self.storage[0].shape[0]
        for _ in range(steps):
            index = torch.randint(n, (self.batch_size,))
            total, terms = self.loss(*(column[index] for column in self.storage))
            self.optimizer.zero_grad(set_to_none=True)
            total.backward()
            if self.max_grad_norm is not None:
                torch.nn.utils.clip_grad_norm_(self.params, self.max_grad_norm, foreach=True)
            self.optimizer.step()
            with torch.no_grad():
                for net, target in zip(self.qnets, self.targets):
                    torch._foreach_lerp_(list(target.parameters()), list(net.parameters()), self.tau)
            history.append(terms)
        torch.stack(history).mean(0).tolist()
        return steps


def before_sac_update(loss, optimizer, target_updater, replay_buffer, sac_cfg, num_steps) -> int:
    """``builders.sac_update`` in its straightforward form (Adam and the clip without foreach/fused)."""
    params = list(loss.parameters())
    history = []
    for _ in range(num_steps):
        terms = loss(replay_buffer.sample())
        total = terms["loss_actor"] + terms["loss_qvalue"] + terms["loss_alpha"]
        optimizer.zero_grad(set_to_none=True)
        total.backward()
        torch.nn.utils.clip_grad_norm_(params, sac_cfg.max_grad_norm)
        optimizer.step()
        target_updater.step()
        history.append(torch.stack([terms[key].detach() for key in ("loss_actor", "loss_qvalue", "loss_alpha")]))
    torch.stack(history).mean(0).tolist()
    return num_steps


def sac_variants(args) -> dict[str, Callable[[], int]]:
    """The SAC updates to time, on a replay buffer of one collected batch (3,200 transitions)."""
    cfg = load_config(SACTrainConfig, CONFIGS / "sac.yaml", ["collector.total_frames=3200"])
    torch.manual_seed(0)
    env = builders.make_env(cfg.env, seed=0)
    actor, qvalue = builders.make_sac_actor_critic(env, cfg.sac)
    collector = builders.make_collector(env, actor, cfg.collector, cfg.env, "cpu")
    data = next(iter(collector))
    collector.shutdown()
    steps = args.sac_steps

    def ours(compile: bool, before: bool = False):
        if before:  # vmap'd twin critics
            loss = SACLoss(copy.deepcopy(actor), copy.deepcopy(qvalue), num_qvalue_nets=2,
                           alpha_init=cfg.sac.alpha_init, loss_function="l2")
            loss.make_value_estimator(gamma=cfg.sac.gamma)
        else:
            loss = builders.make_sac_loss(copy.deepcopy(actor), copy.deepcopy(qvalue), cfg.sac)
        target_updater = SoftUpdate(loss, tau=cfg.sac.tau)
        optimizer = torch.optim.Adam(loss.parameters(), lr=cfg.sac.lr, fused=not before)
        replay_buffer = builders.make_replay_buffer(cfg.sac)
        replay_buffer.extend(data.reshape(-1))
        if before:
            return lambda: before_sac_update(loss, optimizer, target_updater, replay_buffer, cfg.sac, steps)
        train_loss = builders.maybe_compile(loss, compile)

        def update() -> int:
            updates.sac_update(train_loss, optimizer, target_updater, replay_buffer, cfg.sac, steps)
            return steps

        return update

    variants = {"before": ours(False, before=True), "ours": ours(False)}
    plain = PlainSAC(actor, qvalue, data, cfg.sac)
    variants["plain torch"] = lambda: plain.update(steps)
    if args.compile:
        variants["ours, compiled"] = ours(True)
        compiled = PlainSAC(actor, qvalue, data, cfg.sac, compile=True)
        variants["plain torch, compiled"] = lambda: compiled.update(steps)
    return variants


# ------------------------------------------------------------------------------------------ main
def time_variants(variants: dict[str, Callable[[], int]], repeats: int) -> dict[str, dict]:
    """Median ms per gradient step of each variant, the variants interleaved in every repeat.

    The first call of each variant is a warm-up (for a compiled variant: the compilation,
    whose time is reported as ``first_s``).
    """
    out = {}
    for name, update in variants.items():
        start = time.perf_counter()
        update()
        out[name] = {"first_s": time.perf_counter() - start, "ms": []}
    for _ in range(repeats):
        for name, update in variants.items():
            start = time.perf_counter()
            steps = update()
            out[name]["ms"].append(1e3 * (time.perf_counter() - start) / steps)
    for row in out.values():
        row["median_ms"] = statistics.median(row["ms"])
    return out


def _with_threads(update: Callable[[], int], threads: int) -> Callable[[], int]:
    def run() -> int:
        torch.set_num_threads(threads)
        return update()

    return run


def report(algorithm: str, rows: dict[str, dict]) -> list[str]:
    plain = next(row for name, row in rows.items() if name.startswith("plain torch"))["median_ms"]
    lines = []
    for name, row in rows.items():
        compile_note = f"  (first update {row['first_s']:.1f} s: compiling)" if "compiled" in name else ""
        lines.append(f"| {algorithm} | {name} | {row['median_ms']:.2f} | {row['median_ms'] / plain:.2f} "
                     f"| {min(row['ms']):.2f} - {max(row['ms']):.2f} |{compile_note}")
    return lines


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--algorithms", nargs="+", default=["ppo", "sac"], choices=["ppo", "sac"])
    parser.add_argument("--repeats", type=int, default=7, help="timed updates per variant (median)")
    parser.add_argument("--sac-steps", type=int, default=20, help="gradient steps of one timed SAC update")
    parser.add_argument("--threads", type=int, nargs="+", default=[1],
                        help="torch intra-op threads; several values (e.g. 1 2) time each variant at each, interleaved")
    parser.add_argument("--compile", action="store_true", help="also time the torch.compile'd losses")
    parser.add_argument("--quick", action="store_true", help="smoke run: 2 repeats, 4 SAC steps")
    args = parser.parse_args(argv)
    if args.quick:
        args.repeats, args.sac_steps = 2, 4
    torch.set_num_threads(args.threads[0])
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"{platform.machine()}, {os.cpu_count()} CPUs, torch {torch.__version__}, {'/'.join(map(str, args.threads))} thread(s), "
          f"load average {load:.2f} at start; median of {args.repeats} interleaved updates")
    print("| update | variant | ms per gradient step | / plain torch | range (ms) |")
    print("|---|---|---:|---:|---|")
    results = {}
    for algorithm in args.algorithms:
        variants = ppo_variants(args) if algorithm == "ppo" else sac_variants(args)
        if len(args.threads) > 1:
            variants = {f"{name}, {threads} thread(s)": _with_threads(update, threads)
                        for name, update in variants.items() for threads in args.threads}
        results[algorithm] = time_variants(variants, args.repeats)
        for line in report(algorithm.upper(), results[algorithm]):
            print(line, flush=True)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"load average {load:.2f} at the end")
    for algorithm, rows in results.items():
        if "ours" not in rows:
            continue
        ratio = rows["ours"]["median_ms"] / rows["plain torch"]["median_ms"]
        print(f"- {algorithm.upper()}: ours / plain torch = {ratio:.2f} eager (goal <= {GOAL_RATIO}): "
              f"{'met' if ratio <= GOAL_RATIO else 'NOT met'}")
    return results


if __name__ == "__main__":
    main()
