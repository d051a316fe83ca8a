"""SAC + SRPO (Self-Reflection Policy Optimization, off-policy), on the ACC simulator by default.

    python recipes/sac_srpo.py                                  # ~3 min on 2 cores
    python recipes/sac_srpo.py env.name=highway srpo.lam=0.5 seed=3
    python recipes/sac_srpo.py env.name=gym env.gym.id=Hopper-v5  # any gymnasium task (docs/gym.md)
    python recipes/sac_srpo.py sac.utd_ratio=0.25               # more gradient steps per frame
    python recipes/sac_srpo.py recipe=sac                       # the SAC baseline (= recipes/sac.py)
    python recipes/sac_srpo.py srpo.probe_episodes=8            # score the policy by on-policy probes
    python recipes/sac_srpo.py print_config=true                # show the resolved config
    python recipes/sac_srpo.py resume=runs/<run dir>            # continue from the last checkpoint

Algorithm 1 of the paper with an off-policy learner; by default each trajectory is scored
on-policy, when it is written to the replay buffer:
  1. pi_ref <- pi_0; J_ref from the first batch (done by SelfReflectionScore on first use)
  2. for each iteration: collect a batch of whole trajectories with the stochastic policy pi
  3.   write it to the replay buffer; SRPO (appended to it) runs at write time, on these on-policy
       trajectories: ("next", "shaped_reward") = r + lambda g w is stored with each transition
       and never recomputed on replayed minibatches
  4.   utd_ratio x frames SAC gradient steps on uniform minibatches, on the stored shaped reward
  5.   every K iterations: pi_ref <- pi, J_ref <- returns of the batch that made it

With ``srpo.probe_episodes=M > 0`` (the paper's note (ii) in its probe form) the collected data
is not scored: at write time the buffer stores each trajectory's rank weights of both signs;
every ``srpo.probe_interval`` iterations (default: K), after the update and before the reference
moves, M on-policy episodes of the current policy are scored against the reference (their
returns feed J_ref and sigma_J); replayed minibatches are shaped at sample time with that latest
probe's mean score, ``r + lambda g_probe w`` (why the probe's score and not the stored
trajectory's own: :class:`torchrl_srpo.ProbeScoreShaping`). Probe frames count in
``collector.total_frames`` (fewer iterations are collected) and in the logged ``frames``
(``probe_frames``: this iteration's).

The replay buffer (with its transforms' state) is checkpointed with the networks, so
``resume=`` continues exactly.
"""
from __future__ import annotations

import sys
import time

import torch
from torchrl.objectives import SoftUpdate

from torchrl_srpo.training import builders, updates
from torchrl_srpo.training.config import to_dataclass
from torchrl_srpo.training.experiment import Experiment
from torchrl_srpo.training.probes import OnPolicyProbes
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
        actor, qvalue = builders.make_sac_actor_critic(env, cfg.sac, cfg.device,
                                                      encoder=builders.make_encoder(cfg.env, env, running_statistics=False))
        loss = builders.make_sac_loss(actor, qvalue, cfg.sac)  # twin-Q SACLoss with its TD(0) target
        probes, srpo, reference = None, None, None
        if cfg.srpo.enabled and cfg.srpo.probe_episodes > 0:  # scores from on-policy probes, shaping at sample time
            score, shaping, reference = builders.make_probe_srpo(cfg.srpo, actor, cfg.sac.gamma)
            batched = cfg.env.name in ("acc", "gym") or cfg.env.highway.backend == "batched"  # else: highway-env processes
            probe_env = experiment.closing(builders.make_env(
                cfg.env, seed=cfg.seed, device=cfg.device, num_envs=cfg.srpo.probe_episodes if batched else 1))
            probes = OnPolicyProbes(probe_env, score, shaping, episodes=cfg.srpo.probe_episodes,
                                    steps=builders.episode_steps(cfg.env),
                                    interval=cfg.srpo.probe_interval or cfg.srpo.update_interval, seed=cfg.seed)
            loss.set_keys(reward=shaping.shaped_reward_key[-1])
        elif cfg.srpo.enabled:  # each trajectory scored when it is written to the replay buffer
            shaping = srpo = to_dataclass(cfg.srpo).build(actor, cfg.sac.gamma, lam_horizon_frames=cfg.collector.total_frames,
                                                          **builders.RECIPE_SRPO_CHECKS)
            srpo.wire(loss)  # the TD target reads ("next", "shaped_reward")
        else:
            shaping = None
        replay_buffer = builders.make_replay_buffer(cfg.sac, shaping)  # shapes at write time
        target_updater = SoftUpdate(loss, tau=cfg.sac.tau)
        optimizer = torch.optim.Adam(loss.parameters(), lr=cfg.sac.lr, fused=True)  # one kernel for all parameters
        experiment.track(actor=actor, loss=loss, optimizer=optimizer, replay_buffer=replay_buffer,
                         reference=reference)  # resume loads them (SRPO's state is the replay buffer's)

        state = experiment.state  # iteration, frames, clock, initial evaluation, RNG states
        if state.initial_eval is None:
            state.initial_eval = evaluate_policy(actor, cfg, quick=True)
        collector = experiment.collector(env, actor, probes=probes)  # probes' frames come out of the budget

        for data in experiment.batches(env, collector):  # seeded, resumable, stops at SIGINT / SIGTERM
            t0 = time.perf_counter()
            iteration, probed = state.iteration, []
            if probes is not None and not reference.initialized:  # pi_0's J_ref, before any update
                probed.append(probes(actor, iteration))
            # Whole trajectories, one after another; what comes back is what was stored (shaped).
            stored = replay_buffer[replay_buffer.extend(data.reshape(-1))]
            warm = len(replay_buffer) >= cfg.sac.warmup_frames
            gradient_steps = round(cfg.sac.utd_ratio * data.numel()) if warm else 0
            losses = updates.sac_update(loss, optimizer, target_updater, replay_buffer, cfg.sac, gradient_steps)
            if probes is not None and probes.due_after(iteration, experiment.budget.iterations):  # pi vs pi_ref, before pi_ref moves
                probed.append(probes(actor, iteration + 1))
            probe_frames = sum(probe.numel() for probe in probed)
            probe_row = {} if probes is None else {
                "probe_frames": probe_frames,
                "probe_score": float(shaping.probe_score),
                "probe_return_discounted": float(score.last_returns.mean()) if probed else float("nan"),
                "srpo_shaping_abs": float((stored["next", "shaped_reward"] - stored["next", "reward"]).abs().mean()),
                "j_ref": float(reference.j_ref), "sigma_j": float(reference.sigma_j),
            }
            if srpo is not None:
                srpo.step()  # hard copy every K iterations (or EMA), J_ref from the batch
            elif reference is not None:
                reference.step()  # the probes' reference
            experiment.log(data.numel() + probe_frames, {
                **batch_metrics(stored, cfg.sac.gamma, srpo), **losses, **probe_row,
                "gradient_steps": gradient_steps, "update_s": time.perf_counter() - t0})
        return finish_run(experiment, actor)


if __name__ == "__main__":
    run_cli(main)
