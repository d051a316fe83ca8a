"""What the recipes log and print: batch metrics, the initial and final evaluation, the summary."""
from __future__ import annotations

import math

from typing import TYPE_CHECKING, Any, Mapping

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictSequential
from torch import nn
from torchrl.envs import ExplorationType, set_exploration_type

from torchrl_srpo.envs.gym import close_env
from torchrl_srpo.eval.acc import evaluate_acc
from torchrl_srpo.eval.metrics import complete_episode_returns
from torchrl_srpo.training import builders
from torchrl_srpo.training.config import to_container as config_dict, to_dataclass
from torchrl_srpo.training.registry import method_label

if TYPE_CHECKING:
    from torchrl_srpo.training.experiment import Experiment

__all__ = [
    "batch_metrics",
    "evaluate_against_adversary",
    "evaluate_policy",
    "finish_run",
    "format_summary",
    "shaping_scale",
    "srpo_setting",
]

def batch_metrics(data: TensorDictBase, gamma: float, srpo: Any | None = None) -> dict[str, float]:
    """Training metrics of one collected batch (complete episodes only), with what ``srpo`` (an
    :class:`~torchrl_srpo.SRPO` that shaped it) did to it."""
    returns, discounted, lengths = complete_episode_returns(data, gamma=gamma)
    nan = float("nan")
    row = {
        "episode_return": float(returns.mean()) if returns.numel() else nan,
        "episode_return_discounted": float(discounted.mean()) if discounted.numel() else nan,
        "episode_length": float(lengths.float().mean()) if lengths.numel() else nan,
        "episodes": int(returns.numel()),
    }
    if ("next", "collision") in data.keys(True):
        row["collision_rate"] = float(data["next", "collision"].float().sum() / max(returns.numel(), 1))
    if srpo is not None:
        row.update(srpo.batch_metrics(data))
    return row


def evaluate_policy(actor: nn.Module, cfg: Any, *, quick: bool = False) -> dict:
    """Deterministic evaluation (ACC: nominal task, with the oracle unless ``quick``; highway: the
    Table I metrics on the nominal and, unless ``quick``, the adversarial test env; gym: the
    episode return on ``eval.episodes`` episodes seeded from ``10_000 + seed``, apart from training's
    ``seed + iteration`` and from the learning curve's, the same episodes before and after training)."""
    if cfg.env.name == "gym":
        from torchrl_srpo.eval.gym import evaluate_gym

        return evaluate_gym(actor, to_dataclass(cfg.env.gym), episodes=int(cfg.eval.episodes),
                            seed=10_000 + int(cfg.seed), device=cfg.device)
    if cfg.env.name == "acc":
        return evaluate_acc(
            actor,
            to_dataclass(cfg.env.acc),
            episodes=cfg.eval.episodes,
            seed=10_000 + cfg.seed,
            oracle_episodes=0 if quick else cfg.eval.oracle_episodes,
            oracle_iterations=cfg.eval.oracle_iterations,
            device=cfg.device,
        )["nominal"]
    from torchrl_srpo.eval.highway import evaluate_highway  # imports highway-env (pygame): lazily

    # highway-env steps one scene at a time: the task's defaults ask for few episodes (configs/highway/)
    episodes = 2 if quick else max(1, int(cfg.eval.episodes))
    highway_cfg = to_dataclass(cfg.env.highway)
    return {
        name: dict(evaluate_highway(actor, highway_cfg, episodes=episodes, adversarial=adversarial, seed=10_000 + cfg.seed))
        for name, adversarial in (("nominal", False), ("adversarial", True))
        if not (quick and adversarial)
    }


@torch.no_grad()
def evaluate_against_adversary(actor: nn.Module, adversary: nn.Module, cfg: Any) -> dict:
    """Deterministic returns of ``actor`` with and without the RARL adversary, on the same episodes.

    Both conditions run the training task with the adversary's transform (see
    :func:`~torchrl_srpo.training.builders.make_adversary_env`) from the same seed; "without"
    leaves the adversary's action at 0, i.e. the nominal task. ``rarl.eval_episodes`` episodes
    (ACC: one batched rollout; highway: rollouts of ``env.num_envs`` workers).

    Returns:
        ``{"without_adversary": {...}, "with_adversary": {...}}``, each with ``return_mean``,
        ``return_std``, ``episodes`` and (where the env reports it) ``collision_rate``.
    """
    episodes = int(cfg.rarl.eval_episodes)
    num_envs = episodes if cfg.env.name == "acc" else int(cfg.env.num_envs)
    env = builders.make_adversary_env(
        builders.make_env(cfg.env, seed=20_000 + cfg.seed, device=cfg.device, num_envs=num_envs), cfg.env, cfg.rarl
    )
    steps = builders.episode_steps(cfg.env)
    rollouts = -(-episodes // max(1, env.batch_size.numel()))
    results = {}
    for condition, policy in (("without_adversary", actor), ("with_adversary", TensorDictSequential(actor, adversary))):
        env.set_seed(20_000 + cfg.seed)
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            batches = [env.rollout(steps, policy, break_when_any_done=False) for _ in range(rollouts)]
        returns = torch.cat([complete_episode_returns(batch)[0] for batch in batches])[:episodes]
        collisions = [batch["next", "collision"].any(-2).float() for batch in batches
                      if ("next", "collision") in batch.keys(True)]
        row = {
            "return_mean": float(returns.mean()) if returns.numel() else float("nan"),
            "return_std": float(returns.std()) if returns.numel() > 1 else 0.0,
            "episodes": int(returns.numel()),
        }
        if collisions:
            row["collision_rate"] = float(torch.cat([c.reshape(-1) for c in collisions])[:episodes].mean())
        results[condition] = row
    close_env(env)  # a batched env raises torch's thread count when it closes: kept as it was
    return results


def _simulator(cfg: Any) -> str:
    """What the run trained on, in words (highway: the backend; evaluation is on highway-env)."""
    if cfg.env.name == "gym":
        return f"gymnasium {cfg.env.gym.id}"
    if cfg.env.name != "highway":
        return cfg.env.name
    backend = cfg.env.highway.backend
    trained = "the batched highway-v0 simulator" if backend == "batched" else "highway-env"
    return f"{trained} (evaluated on highway-env)"


SHAPING_KEY, ADVANTAGE_KEY = "srpo_shaping_abs", "advantage_abs"  # metrics.csv: mean |lambda g w|, mean |A|


def srpo_setting(cfg: Any, rows: list[Mapping[str, str]]) -> dict | None:
    """SRPO's strength in a run: ``lam``, ``lam_units`` and the measured ``shaping_scale``, the
    mean per-step ``|lambda g w|`` over training divided by the mean per-step ``|A|`` (from the
    logged rows); ``None`` for a run without SRPO.

    Examples:
        >>> from torchrl_srpo.training.config import PPOTrainConfig, load_config
        >>> cfg = load_config(PPOTrainConfig)
        >>> rows = [{"srpo_shaping_abs": "0.1", "advantage_abs": "2.0"}, {"srpo_shaping_abs": "0.3", "advantage_abs": "2.0"}]
        >>> srpo_setting(cfg, rows)["shaping_scale"]
        0.1
    """
    srpo = cfg.get("srpo") if hasattr(cfg, "get") else None
    if srpo is None or not srpo.enabled:
        return None
    return {"lam": float(srpo.lam), "lam_units": str(srpo.lam_units), "shaping_scale": shaping_scale(rows)}


def shaping_scale(rows: list[Mapping[str, str]]) -> float | None:
    """The mean over logged rows of the per-step ``|lambda g w|`` divided by that of the per-step
    ``|A|``; blank and NaN cells are left out. ``None`` where either is never logged or ``|A|`` is 0.

    Examples:
        >>> shaping_scale([{"srpo_shaping_abs": "0.1", "advantage_abs": "2.0"}, {"srpo_shaping_abs": "nan", "advantage_abs": ""}])
        0.05
    """
    def mean(key: str) -> float | None:
        values = [float(r[key]) for r in rows if r.get(key) not in (None, "")]
        values = [v for v in values if not math.isnan(v)]
        return sum(values) / len(values) if values else None

    shaping, advantage = mean(SHAPING_KEY), mean(ADVANTAGE_KEY)
    if shaping is None or advantage is None or advantage <= 0:
        return None
    return shaping / advantage


def finish_run(experiment: Experiment, actor: nn.Module, *, adversary: nn.Module | None = None) -> dict:
    """Final evaluation, learning curve, ``summary.json`` and the printed summary of a trained run.

    ``wall_time_s`` is the training time of all the run's segments (a resumed run adds to the
    time saved with its checkpoint); ``segments`` lists each start and resume with the config
    values it changed.

    Args:
        experiment: the run.
        actor: the trained policy.
        adversary: RARL's adversary; the protagonist is then also evaluated with and without it
            (:func:`evaluate_against_adversary`, under ``"adversarial_eval"``).
    """
    cfg, run, state = experiment.cfg, experiment.run, experiment.state
    wall_time = state.tick()  # training time only: a resume restarts from the checkpoint's clock
    final = evaluate_policy(actor, cfg)
    method = method_label(cfg)
    run.plot_curve(ys=("episode_return",), title=f"{method} on {cfg.env.name} (seed {cfg.seed})")
    summary = {
        "method": method,
        "env": cfg.env.name,
        "simulator": _simulator(cfg),
        "seed": cfg.seed,
        "frames": state.frames,
        "iterations": state.iteration,
        "wall_time_s": wall_time,
        "eval_curve_s": state.curve_s,  # the learning curve's evaluations, not in wall_time_s
        "segments": state.segments,
        "initial_eval": state.initial_eval,
        "final_eval": final,
        "run_dir": str(run.path),
        "config": config_dict(cfg),
    }
    srpo = srpo_setting(cfg, run.read_metrics())
    if srpo is not None:
        summary["srpo"] = srpo
    if adversary is not None:
        summary["adversarial_eval"] = evaluate_against_adversary(actor, adversary, cfg)
    run.write_summary(summary)
    print(format_summary(summary))
    return summary


def format_summary(summary: Mapping[str, Any]) -> str:
    final, initial = summary["final_eval"], summary["initial_eval"] or {}
    lines = [
        f"{summary['method']} on {summary.get('simulator', summary['env'])}: {summary['frames']:,} frames, "
        f"{summary['iterations']} iterations, {summary['wall_time_s']:.0f} s",
    ]
    if summary["env"] == "gym":
        n = summary["config"]["eval"]["episodes"]
        lines.append(f"  episode return, {n} evaluation episodes (seeds from {final['eval_seed']}), "
                     "deterministic policy:")
        lines.append(f"    untrained policy   {initial.get('return_mean', float('nan')):9.2f}")
        lines.append(f"    trained policy     {final['return_mean']:9.2f}  (std {final['return_std']:.2f}, "
                     f"mean length {final['episode_length_mean']:.0f} steps)")
    elif "return_mean" in final:
        n = summary["config"]["eval"]["episodes"]
        lines.append(
            f"  episode return, nominal task, {n} fixed evaluation episodes, deterministic policy:"
        )
        lines.append(f"    untrained policy   {initial.get('return_mean', float('nan')):9.2f}")
        lines.append(
            f"    trained policy     {final['return_mean']:9.2f}  (std {final['return_std']:.2f}, "
            f"collisions {100 * final['collision_rate']:.0f} %)"
        )
        lines.append(f"    random policy      {final['random_mean']:9.2f}")
        if "oracle_mean" in final:
            covered = int(final.get("oracle_episodes", summary["config"]["eval"]["oracle_episodes"]))
            where = ("(on the same episodes)" if covered >= n else
                     f"(on the first {covered} of them, where the trained policy gets {final['oracle_policy_mean']:.2f})")
            lines.append(f"    oracle             {final['oracle_mean']:9.2f}  {where}")
            lines.append(
                f"  normalised score (0 = random, 1 = oracle): {final['normalized']:.3f};  "
                f"cost ratio R_oracle / R: {final.get('oracle_ratio', float('nan')):.3f}"
            )
    else:
        lines.append(f"  per-step violations (Table I), deterministic policy, mean ± std over {summary['config']['eval']['episodes']} episode(s) per env:")
        lines.append(f"    {'':24}" + "".join(f"{name:>22}" for name in final))
        for metric in ("velocity_violation", "time_headway_violation", "impulsivity", "distance_violation"):
            cells = "".join(f"{env[metric + '_mean']:>13.3f} ± {env[metric + '_std']:<6.3f}" for env in final.values())
            lines.append(f"    {metric:24}{cells}")
        lines.append(f"    {'crash rate':24}" + "".join(f"{env['crash_rate']:>22.2f}" for env in final.values()))
        lines.append(f"    {'episode length':24}" + "".join(f"{env['episode_length_mean']:>22.1f}" for env in final.values()))
    if "adversarial_eval" in summary:
        without, with_ = summary["adversarial_eval"]["without_adversary"], summary["adversarial_eval"]["with_adversary"]
        lines.append(f"  trained policy against the trained adversary ({with_['episodes']} episodes, both deterministic):")
        for name, row in (("without adversary", without), ("with adversary", with_)):
            collisions = f", collisions {100 * row['collision_rate']:.0f} %" if "collision_rate" in row else ""
            lines.append(f"    {name:18s} {row['return_mean']:9.2f}  (std {row['return_std']:.2f}{collisions})")
    if summary.get("srpo"):
        srpo = summary["srpo"]
        units = "sigma_J" if srpo["lam_units"] == "sigma" else "reward units"
        scale = "not logged" if srpo["shaping_scale"] is None else f"{100 * srpo['shaping_scale']:.2f} % of |A|"
        lines.append(f"  SRPO: lambda = {srpo['lam']:g} in {units}; shaping |lambda g w| over training: {scale}")
    lines.append(f"  run directory: {summary['run_dir']}")
    return "\n".join(lines)
