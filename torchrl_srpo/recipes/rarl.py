"""RARL (robust adversarial RL, Pinto et al. 2017) with PPO, on the ACC simulator by default.

    python recipes/rarl.py                                      # ~1-2 min on 2 cores
    python recipes/rarl.py env.name=highway rarl.disturbance_scale=0.3 seed=3
    python recipes/rarl.py rarl.protagonist_iterations=2        # longer protagonist turns
    python recipes/rarl.py print_config=true                    # show the resolved config
    python recipes/rarl.py resume=runs/<run dir>                # continue from the last checkpoint

A zero-sum game between the protagonist (the driving policy) and an adversary that injects a
bounded disturbance through the ``AdversarialPerturbation`` transform (ACC: the lead vehicle's
acceleration, up to ``rarl.disturbance_scale`` m/s^2; highway: added to the ego action):
  1. every iteration: collect a batch in which both players act (each writes its own action
     and log-prob; the adversary's reward is -reward, under its own key)
  2.   the player whose turn it is takes a clipped-PPO update with its own critic and GAE:
       protagonist on the reward (SRPO-shaped if srpo.enabled), adversary on -reward;
       the other player is frozen
  3. turns alternate: rarl.protagonist_iterations, then rarl.adversary_iterations
The protagonist is evaluated on the nominal task and, at the end, with and without the adversary.
"""
from __future__ import annotations

import sys
import time

import torch
from tensordict.nn import TensorDictSequential

from torchrl_srpo.training import builders, updates
from torchrl_srpo.training.config import to_dataclass
from torchrl_srpo.training.experiment import Experiment
from torchrl_srpo.training.reporting import batch_metrics, evaluate_policy, finish_run
from torchrl_srpo.training.run import run_cli


def main(argv: list[str] | None = None) -> dict | None:
    experiment = Experiment.from_command_line(sys.argv[1:] if argv is None else argv, recipe="rarl")
    if experiment is None:  # print_config=true
        return None
    with experiment:  # every exit closes the envs (and their worker processes)
        cfg = experiment.cfg
        builders.setup_torch(cfg)
        env = experiment.closing(builders.make_adversary_env(
            builders.make_env(cfg.env, seed=cfg.seed, device=cfg.device), cfg.env, cfg.rarl))
        encoder = builders.make_encoder(cfg.env, env)
        actor, critic = builders.make_ppo_actor_critic(env, cfg.ppo, cfg.device, encoder=encoder)
        adversary, adversary_critic = builders.make_adversary_actor_critic(env, cfg.ppo, cfg.rarl, cfg.device,
                                                                           encoder=encoder)
        players = {
            "protagonist": builders.make_ppo_loss(actor, critic, cfg.ppo),
            "adversary": builders.make_ppo_loss(adversary, adversary_critic, cfg.ppo, keys=builders.ADVERSARY_KEYS),
        }
        srpo = None  # srpo.enabled=false: plain RARL
        if cfg.srpo.enabled:  # the protagonist learns from the SRPO-shaped reward
            protagonist_share = cfg.rarl.protagonist_iterations / (cfg.rarl.protagonist_iterations
                                                                   + cfg.rarl.adversary_iterations)
            srpo = to_dataclass(cfg.srpo).build(actor, cfg.ppo.gamma, critic=critic, gae_lambda=cfg.ppo.gae_lambda,
                                                lam_horizon_frames=round(protagonist_share * cfg.collector.total_frames),
                                                **builders.RECIPE_SRPO_CHECKS)  # the run logs what they check
            srpo.wire(players["protagonist"])
        optimizers = {name: torch.optim.Adam(loss.parameters(), lr=cfg.ppo.lr, eps=cfg.ppo.adam_eps, fused=True)
                      for name, loss in players.items()}
        train_losses = {name: builders.maybe_compile(loss, cfg.compile) for name, loss in players.items()}
        experiment.track(actor=actor, critic=critic, adversary=adversary, adversary_critic=adversary_critic,
                         optimizer=optimizers["protagonist"], adversary_optimizer=optimizers["adversary"],
                         srpo=srpo)  # resume loads them

        state = experiment.state  # iteration, frames, clock, initial evaluation, RNG states
        if state.initial_eval is None:
            state.initial_eval = evaluate_policy(actor, cfg, quick=True)
        both_players = TensorDictSequential(actor, adversary)
        collector = experiment.collector(env, both_players)  # what is left of collector.total_frames

        for data in experiment.batches(env, collector):  # seeded, resumable, stops at SIGINT / SIGTERM
            t0 = time.perf_counter()
            player = builders.rarl_player(state.iteration, cfg.rarl)
            shaped = player == "protagonist" and srpo is not None
            if shaped:
                data = srpo(data)  # ("next", "shaped_reward"); the env reward (and the adversary's) untouched
            with torch.no_grad():
                players[player].value_estimator(data)  # this player's GAE
            losses = updates.ppo_epochs(train_losses[player], optimizers[player], data, cfg.ppo)
            if shaped:
                srpo.step(data)  # pi_ref moves with the protagonist's updates only
            experiment.log(data.numel(), {**batch_metrics(data, cfg.ppo.gamma, srpo if shaped else None),
                                          "adversary_turn": int(player == "adversary"), **losses,
                                          "update_s": time.perf_counter() - t0}, turn=player)
        return finish_run(experiment, actor, adversary=adversary)


if __name__ == "__main__":
    run_cli(main)
