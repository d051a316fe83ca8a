"""SAC + SRPO (Self-Reflection Policy Optimization, off-policy), on the ACC simulator by default.

    python recipes/sac_srpo.py                                  # ~3 min on 2 cores
    python recipes/sac_srpo.py env.name=highway srpo.lam=0.5 seed=3
    python recipes/sac_srpo.py sac.utd_ratio=0.25               # more gradient steps per frame
    python recipes/sac_srpo.py recipe=sac                       # the SAC baseline (= recipes/sac.py)
    python recipes/sac_srpo.py print_config=true                # show the resolved config
    python recipes/sac_srpo.py resume=runs/<run dir>            # continue from the last checkpoint

Algorithm 1 of the paper with an off-policy learner (the paper's practical note (ii)):
  1. pi_ref <- pi_0; J_ref from the first batch (done by SelfReflectionScore on first use)
  2. for each iteration: collect a batch of whole trajectories with the stochastic policy pi
  3.   write it to the replay buffer; the SRPO chain runs at write time, on these on-policy
       trajectories: ("next", "shaped_reward") = r + lambda g w is stored with each transition
       and never recomputed on replayed minibatches
  4.   utd_ratio x frames SAC gradient steps on uniform minibatches, on the stored shaped reward
  5.   every K iterations: pi_ref <- pi, J_ref <- returns of the batch that made it

The replay buffer is checkpointed with the networks, so ``resume=`` continues exactly.
"""
from __future__ import annotations

import sys
import time

import torch
from torchrl.objectives import SoftUpdate

from torchrl_srpo.training import builders
from torchrl_srpo.training.experiment import Experiment
from torchrl_srpo.training.reporting import batch_metrics, evaluate_policy, finish_run
from torchrl_srpo.training.run import run_cli


def main(argv: list[str] | None = None) -> dict | None:
    experiment = Experiment.from_command_line(sys.argv[1:] if argv is None else argv, recipe="sac_srpo")
    if experiment is None:  # print_config=true
        return None
    with experiment:  # every exit closes the envs (and their worker processes)
        cfg = experiment.cfg
        builders.setup_torch(cfg)
        env = experiment.closing(builders.make_env(cfg.env, seed=cfg.seed, device=cfg.device))
        actor, qvalue = builders.make_sac_actor_critic(env, cfg.sac, cfg.device)
        shaping, reference = builders.make_srpo(cfg.srpo, actor, cfg.sac.gamma)
        replay_buffer = builders.make_replay_buffer(cfg.sac, shaping)  # shaping runs when data is written
        loss = builders.make_sac_loss(actor, qvalue, cfg.sac, shaped=shaping is not None)
        target_updater = SoftUpdate(loss, tau=cfg.sac.tau)
        optimizer = torch.optim.Adam(loss.parameters(), lr=cfg.sac.lr, fused=True)  # one kernel for all parameters
        experiment.track(actor=actor, loss=loss, optimizer=optimizer, replay_buffer=replay_buffer,
                         reference=reference)  # resume loads them

        state = experiment.state  # iteration, frames, clock, initial evaluation, RNG states
        if state.initial_eval is None:
            state.initial_eval = evaluate_policy(actor, cfg, quick=True)
        collector = experiment.closing(
            builders.make_collector(env, actor, cfg.collector, cfg.env, cfg.device, frames_done=state.frames))

        for data in experiment.batches(env, collector):  # seeded, resumable, stops at SIGINT / SIGTERM
            t0 = time.perf_counter()
            # Whole trajectories, one after another; what comes back is what was stored (shaped).
            stored = replay_buffer[replay_buffer.extend(data.reshape(-1))]
            warm = len(replay_buffer) >= cfg.sac.warmup_frames
            gradient_steps = round(cfg.sac.utd_ratio * data.numel()) if warm else 0
            losses = builders.sac_update(loss, optimizer, target_updater, replay_buffer, cfg.sac, gradient_steps)
            if reference is not None:
                reference.step()  # hard copy every K iterations (or EMA), J_ref from the batch
            experiment.log(data.numel(), {**batch_metrics(stored, cfg.sac.gamma, reference), **losses,
                                          "gradient_steps": gradient_steps, "update_s": time.perf_counter() - t0})
        return finish_run(experiment, actor)


if __name__ == "__main__":
    run_cli(main)
