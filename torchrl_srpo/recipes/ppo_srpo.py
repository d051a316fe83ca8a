"""PPO + SRPO (Self-Reflection Policy Optimization), on the ACC simulator by default.

    python recipes/ppo_srpo.py                                  # the main job: ~70 s on 2 idle cores (54 s training)
    python recipes/ppo_srpo.py compile=true                     # torch.compile the loss (slower in the main job)
    python recipes/ppo_srpo.py env.name=highway srpo.lam=0.5 seed=3
    python recipes/ppo_srpo.py env.name=gym env.gym.id=Hopper-v5  # any gymnasium task (docs/gym.md)
    python recipes/ppo_srpo.py srpo.credit=uniform              # trajectory-level shaping ablation
    python recipes/ppo_srpo.py recipe=ppo                       # the PPO baseline (= recipes/ppo.py)
    python recipes/ppo_srpo.py print_config=true                # show the resolved config
    python recipes/ppo_srpo.py resume=runs/<run dir>            # continue from the last checkpoint

Algorithm 1 of the paper, with stock TorchRL pieces and the SRPO object:
  1. pi_ref <- pi_0; J_ref from the first batch (SRPO does it on first use)
  2. for each iteration: collect a batch of whole trajectories with pi
  3.   srpo(data): score each trajectory against J_ref (Eqs. 2-4) and spread the score over its
       steps by rank (Eqs. 6-8): ("next", "shaped_reward") = r + lambda g w
  4.   GAE on the shaped reward (srpo.wire(loss) points the loss's GAE at it), clipped PPO epochs
       (gym tasks: the shaped reward divided by a running std of the env's returns, the rate annealed)
  5.   srpo.step(data): every K iterations pi_ref <- pi, J_ref <- returns of the batch that made it
"""
from __future__ import annotations

import sys
import time

import torch

from torchrl_srpo.training import builders, updates
from torchrl_srpo.training.config import to_dataclass
from torchrl_srpo.training.experiment import Experiment
from torchrl_srpo.training.reporting import batch_metrics, evaluate_policy, finish_run
from torchrl_srpo.training.run import run_cli


def main(argv: list[str] | None = None) -> dict | None:
    experiment = Experiment.from_command_line(sys.argv[1:] if argv is None else argv, recipe="ppo_srpo")
    if experiment is None:  # print_config=true
        return None
    with experiment:  # every exit closes the envs (and their worker processes)
        cfg = experiment.cfg
        builders.setup_torch(cfg)
        env = experiment.closing(builders.make_env(cfg.env, seed=cfg.seed, device=cfg.device))
        encoder = builders.make_encoder(cfg.env, env)  # gym: running observation statistics, saved with the networks
        actor, critic = builders.make_ppo_actor_critic(env, cfg.ppo, cfg.device, encoder=encoder)
        loss = builders.make_ppo_loss(actor, critic, cfg.ppo)  # ClipPPOLoss with its GAE
        srpo = None  # recipe=ppo: the baseline
        if cfg.srpo.enabled:
            srpo = to_dataclass(cfg.srpo).build(actor, cfg.ppo.gamma, critic=critic, gae_lambda=cfg.ppo.gae_lambda,
                                                lam_horizon_frames=cfg.collector.total_frames,
                                                **builders.RECIPE_SRPO_CHECKS)  # the run logs what they check
            srpo.wire(loss)  # the loss and its GAE read ("next", "shaped_reward")
        reward_scaling = builders.make_reward_scaling(loss, cfg.ppo)  # gym: ("next", "scaled_reward"), what the loss reads
        optimizer = torch.optim.Adam(loss.parameters(), lr=cfg.ppo.lr, eps=cfg.ppo.adam_eps, fused=True)  # one kernel for all parameters
        train_loss = builders.maybe_compile(loss, cfg.compile)  # compile=true: torch.compile'd forward/backward
        experiment.track(actor=actor, critic=critic, optimizer=optimizer, srpo=srpo,
                         reward_scaling=reward_scaling)  # resume loads them

        state = experiment.state  # iteration, frames, clock, initial evaluation, RNG states
        if state.initial_eval is None:
            state.initial_eval = evaluate_policy(actor, cfg, quick=True)
        collector = experiment.collector(env, actor)  # what is left of collector.total_frames

        for data in experiment.batches(env, collector):  # seeded, resumable, stops at SIGINT / SIGTERM
            t0 = time.perf_counter()
            if srpo is not None:
                data = srpo(data)  # score, rank credit: ("next", "shaped_reward"); the env reward is untouched
            if reward_scaling is not None:
                data = reward_scaling(data)  # the loss's reward / running std of the env's discounted returns
            lr = updates.schedule_learning_rate(optimizer, cfg.ppo, state.iteration, experiment.budget.iterations)
            with torch.no_grad():
                loss.value_estimator(data)  # GAE: "advantage" and "value_target"
            losses = updates.ppo_epochs(train_loss, optimizer, data, cfg.ppo)  # clipped PPO, minibatch epochs
            if srpo is not None:
                srpo.step(data)  # pi_ref: hard copy every K iterations (or EMA); running |A|
            builders.update_observation_statistics(encoder, data)  # after the update: the next batch normalises by them
            scale = {} if reward_scaling is None else {"reward_scale": reward_scaling.scale.item()}
            experiment.log(data.numel(), {**batch_metrics(data, cfg.ppo.gamma, srpo), **losses, "lr": lr, **scale,
                                          "update_s": time.perf_counter() - t0})
        return finish_run(experiment, actor)


if __name__ == "__main__":
    run_cli(main)
