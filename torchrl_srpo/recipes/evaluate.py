"""Evaluates trained checkpoints on the paper's test conditions, one column per method.

    python recipes/evaluate.py runs/<run dir>                       # one run
    python recipes/evaluate.py runs/ppo_srpo-* runs/ppo-*            # several methods / seeds at once
    python recipes/evaluate.py runs/<run dir> episodes=64 oracle_episodes=16 out=eval.csv
    python recipes/evaluate.py runs/<run dir> render_episodes=2      # + what the policy does, drawn
    python recipes/evaluate.py runs/ppo-* highway_judge=batched     # highway: the batched judge, highway-env beside it
    python -m torchrl_srpo.recipes.evaluate runs/<run dir>          # the same, from an installed package

ACC runs are evaluated at the lead-noise variances 0/1/2/4 (Fig. 6) and in the three OOD
environments (Table II: friction/perception 0.2/1.0, 0.5/0.2, 1.0/1.0); highway runs on the
nominal and the adversarial test env with the Table I violation metrics; gymnasium runs
(``env.name=gym``) on ``episodes`` fresh episodes of their own task (the row's ``condition``),
beside their end-of-training return (``train_return``: the training episodes of the last 10
iterations, from ``metrics.csv``). The policy is deterministic and each run is scored on its own
scenario draw, from seed ``seed`` + its run seed (each row's ``eval_seed``): the methods of one
seed meet the same scenarios, so columns are comparable, and the draw's noise is in the spread
over seeds. Every part of a run's evaluation uses that draw: its scores, its oracle or planner
reference and its drawn episodes. ACC returns are also given as a fraction of the oracle's: the
normalised score
``(R - R_random) / (R_oracle - R_random)`` (0 = uniform random policy, 1 = oracle), on
``oracle_episodes`` scenarios per condition. Highway returns likewise as a fraction of the
planner's (:mod:`torchrl_srpo.envs.highway.planner`, 0 = random, 1 = planner; the lane-keeping
IDM controller's return is printed beside them), on
``planner_episodes`` scenarios per env (initial scenes and adversarial noise drawn from the run's
``eval_seed``, run on the batched simulator, which is step-exact with highway-env), under the
run's reward (raw or ``env.highway.reward.normalize``); NaN (``-`` in the table) where the
planner does not beat the random policy. The planner is solved once per seed and env, for all
the methods of that seed: about a minute per seed for 4 episodes on one core, nearly all of it
the adversarial env, so a 10-seed study spends about 10 minutes on it (one shared draw took one).

Runs are grouped by method (``PPO+SRPO``, ``PPO``, ``PPO+traj. shaping``, ``SAC``, ...): with
several runs (seeds) of a method a cell is the mean ± std over runs of their mean; with one
run, ± the std over episodes. ``out`` gets one row per run and condition, and
``<out>_summary.csv`` the table.

Options (``key=value``): ``episodes`` (64), ``oracle_episodes`` (64: the oracle on every scored episode, 0 = no oracle),
``oracle_iterations`` (200), ``highway_episodes`` (10: highway-env episodes per highway test
env), ``highway_judge`` (``highway_env``: every highway run on highway-env itself; ``batched``:
every run on the step-exact batched env, ``batched_episodes`` (64) per env in about a second,
and the first ``highway_env_seeds`` (2) seeds of every method on highway-env as well, the two
judgements set side by side in the summary), ``planner_episodes`` (4, 0 = no
planner), ``seed`` (10000, of the evaluation scenarios: a run is judged on ``seed`` + its own
seed, each row's ``eval_seed``), ``acc_scenarios`` (``per_seed``; ``shared``: every ACC run on
the draw of ``seed`` itself, as evaluations before per-seed draws did; highway and gymnasium runs
have no shared draw), ``conditions`` (``all``, ``noise`` or ``ood``; ACC), ``highway_conditions`` (``test``:
nominal and adversarial, ``ood``: the out-of-distribution test envs of docs/highway.md, or ``all``;
highway), ``out`` (default: beside the
runs, ``<run dir>/eval.csv`` for one run, ``eval.csv`` in the runs' common folder for several),
``progress`` (true), ``render_episodes`` (0), ``video_format`` (``mp4`` or ``gif``),
``workers`` (1: highway-env episodes of that many runs at once, one process each),
``planner_only`` (false; true: rewrite only the planner columns of the runs' rows already in
``out``, e.g. after a change to the planner, without stepping highway-env again; the planner's
scenarios are drawn from each run's seed as above, and a row judged on another seed, such as one
written before per-seed draws, names the planner's in ``planner_seed``), ``num_threads`` (1:
torch's intra-op threads, in this process and in each worker, as training's ``num_threads``;
more threads rarely pay on these small networks and slow down whatever else shares the cores).

highway-env steps one scene at a time, so highway evaluation on it is the slow part (about a
minute per run for 10 + 10 episodes of the paper's two test envs, 2.7 times that with the
out-of-distribution ones; ``highway_judge=batched`` takes about a second a run for 64 episodes of
each): each row says which judge scored it (``judge``: ``batched`` or ``highway_env``). A plain
call judges on highway-env, the simulator ``highway-v0`` names and the judge of the studies
published before the batched one; the highway studies pass ``highway_judge=batched``. Each
finished (run, env, judge) is kept in ``<out>_progress.jsonl``, keyed by the policy's weights and
the settings, and the same command run again after an interruption evaluates only what is missing.

``render_episodes=N`` draws the first N evaluation episodes of every run, those of its own
scenario draw, into ``<run dir>/episodes/``: on ACC one PNG per condition and episode, the policy
beside the oracle on the same scenario (gap, speeds, acceleration, reward terms); on highway one
clip per env (nominal and adversarial) and episode, highway-env's top-down view at the
simulation frequency, named by the episode's return and Table I metrics (highway-env's episodes
of the run's ``eval_seed``: with ``highway_judge=batched`` the batched env draws its own episodes
from that seed). MP4 needs ``imageio-ffmpeg``
(``pip install 'torchrl-srpo[video]'``); ``video_format=gif`` needs only Pillow.
"""
from __future__ import annotations

from torchrl_srpo.studies.evaluation import main
from torchrl_srpo.training.run import run_cli

if __name__ == "__main__":
    run_cli(main, usage=__doc__)
