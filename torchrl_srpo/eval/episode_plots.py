"""ACC episode figures: what a policy does on one scenario, beside what the oracle does on it.

An ACC engineer judges a controller by its traces: does it hold the gap above ``d_safe``,
keep the speed in ``[v_min, v_max]``, brake smoothly? :func:`trace_acc_episode` replays one
scenario (initial state and noise fixed up front, :func:`~torchrl_srpo.envs.acc.oracle.sample_scenarios`)
with a closed-loop policy or an open-loop action sequence through the same
:func:`~torchrl_srpo.envs.acc.dynamics.step_dynamics` the env uses, and records every step;
:func:`plot_acc_episodes` draws traces side by side, one column each (gap with ``d_safe``, ego
and lead speed with the ``[v_min, v_max]`` band, the commanded acceleration, the three
weighted reward terms), and :func:`write_acc_episode_figure` does it for a policy and the
oracle solved on the same scenario.
"""
from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import torch

from torchrl_srpo.envs.acc.dynamics import ACCConfig, measure, observe, step_dynamics
from torchrl_srpo.envs.acc.oracle import ACCScenario, oracle_return

if TYPE_CHECKING:
    from matplotlib.figure import Figure

__all__ = [
    "ACCEpisodeFigure",
    "ACCEpisodeTrace",
    "plot_acc_episodes",
    "scenario_episodes",
    "trace_acc_episode",
    "write_acc_episode_figure",
]

Policy = Callable[[torch.Tensor], torch.Tensor]
"""A closed-loop policy: observation ``[N, 4]`` -> action ``[N]`` or ``[N, 1]`` in [-1, 1]."""

PANELS = ("gap", "speed", "acceleration", "reward terms")
"""The rows of an episode figure, one per quantity."""


@dataclass
class ACCEpisodeTrace:
    """One ACC episode, step by step (up to and including its first collision).

    States have ``T + 1`` entries (the initial one first), per-step quantities ``T``.

    Attributes:
        dt: the step [s].
        gap: true gap [m].
        measured_gap: the gap the policy saw (with perception noise) before each step; for
            an open-loop sequence the true gap.
        ego_speed: ego speed [m/s].
        lead_speed: lead speed [m/s].
        action: the pedal command in [-1, 1].
        acceleration: the ego acceleration it commanded, after the friction limit and the
            rolling and aerodynamic resistance [m/s^2].
        lead_acceleration: the lead's acceleration [m/s^2].
        safety: ``R_safety`` per step.
        efficiency: ``alpha R_eff`` per step (weighted, as in the reward).
        comfort: ``beta R_comfort`` per step (weighted).
        reward: the reward per step.
        collided: whether the episode ended in a collision.
    """

    dt: float
    gap: torch.Tensor
    measured_gap: torch.Tensor
    ego_speed: torch.Tensor
    lead_speed: torch.Tensor
    action: torch.Tensor
    acceleration: torch.Tensor
    lead_acceleration: torch.Tensor
    safety: torch.Tensor
    efficiency: torch.Tensor
    comfort: torch.Tensor
    reward: torch.Tensor
    collided: bool

    @property
    def steps(self) -> int:
        """Number of steps ``T``."""
        return int(self.reward.numel())

    @property
    def episode_return(self) -> float:
        """The undiscounted return (what the evaluation reports)."""
        return float(self.reward.sum())


def scenario_episodes(scenario: ACCScenario, indices: Sequence[int]) -> ACCScenario:
    """The episodes ``indices`` of ``scenario``, as a scenario of their own (e.g. one episode to trace).

    Examples:
        >>> from torchrl_srpo.envs.acc.oracle import sample_scenarios
        >>> scenario = sample_scenarios(num_episodes=4, seed=0)
        >>> one = scenario_episodes(scenario, [2])
        >>> bool((one.initial_states[0] == scenario.initial_states[2]).all())
        True
    """
    count = scenario.initial_states.shape[0]
    indices = list(indices)
    if not indices or not all(0 <= index < count for index in indices):
        raise IndexError(f"scenario_episodes: episodes {indices} out of range for a scenario of {count} episodes")
    pick = torch.tensor(indices, device=scenario.initial_states.device)
    return ACCScenario(
        scenario.params.index(pick),
        scenario.initial_states[pick],
        scenario.lead_noise[pick],
        scenario.perception_noise[pick],
    )


@torch.no_grad()
def trace_acc_episode(
    scenario: ACCScenario, *, policy: Policy | None = None, actions: torch.Tensor | None = None
) -> ACCEpisodeTrace:
    """Replays the one episode of ``scenario`` with a closed-loop ``policy`` or open-loop ``actions``.

    The steps are those of :func:`~torchrl_srpo.envs.acc.oracle.simulate` (the env's equations,
    the same noise), so the trace's return is the episode's return in the evaluation.

    Args:
        scenario: a one-episode scenario (see :func:`scenario_episodes`).
        policy: observation ``[1, 4]`` -> action, on the noisy (normalised) observation.
        actions: an open-loop sequence ``[1, T]`` (e.g. the oracle's).

    Examples:
        >>> from torchrl_srpo.envs.acc.oracle import sample_scenarios, policy_return
        >>> scenario = sample_scenarios(num_episodes=1, seed=0)
        >>> coast = lambda obs: torch.zeros(obs.shape[0])
        >>> trace = trace_acc_episode(scenario, policy=coast)
        >>> trace.collided, trace.steps  # coasting runs into the lead after 4.8 s
        (True, 48)
        >>> abs(trace.episode_return - float(policy_return(scenario, coast).returns)) < 1e-3
        True
    """
    if (policy is None) == (actions is None):
        raise ValueError("trace_acc_episode needs exactly one of `policy` and `actions`")
    if scenario.initial_states.shape[0] != 1:
        raise ValueError(
            f"trace_acc_episode traces one episode, got {scenario.initial_states.shape[0]}; "
            "pick one with scenario_episodes(scenario, [index])"
        )
    params = scenario.params
    state = scenario.initial_states
    horizon = int(params.horizon[0])
    states, measured, records = [state[0]], [], []
    collided = False
    for t in range(horizon):
        if policy is not None:
            observation = observe(state, scenario.perception_noise[:, t], params)
            action = policy(observation).reshape(1).to(state.dtype)
            # the gap the policy saw, in metres (the same draw, before any normalisation)
            measured.append(measure(state, scenario.perception_noise[:, t], params)[0, 0])
        else:
            action = actions[:, t].reshape(1)
            measured.append(state[0, 0])
        noise = scenario.lead_noise[:, t] if params.has_lead_noise else None
        step = step_dynamics(state, action, noise, params)
        records.append(
            torch.stack([
                action.clamp(-1, 1)[0],
                step.ego_acceleration[0],
                step.next_state[0, 3],
                step.safety_reward[0],
                (params.efficiency_weight * step.efficiency_reward)[0],
                (params.comfort_weight * step.comfort_reward)[0],
                step.reward[0],
            ])
        )
        state = step.next_state
        states.append(state[0])
        if bool(step.collision[0]):
            collided = True
            break
    states_t, records_t = torch.stack(states), torch.stack(records)
    action, acceleration, lead_acceleration, safety, efficiency, comfort, reward = records_t.unbind(-1)
    return ACCEpisodeTrace(
        dt=float(params.dt[0]),
        gap=states_t[:, 0],
        measured_gap=torch.stack(measured),
        ego_speed=states_t[:, 1],
        lead_speed=states_t[:, 2],
        action=action,
        acceleration=acceleration,
        lead_acceleration=lead_acceleration,
        safety=safety,
        efficiency=efficiency,
        comfort=comfort,
        reward=reward,
        collided=collided,
    )


def plot_acc_episodes(
    traces: Sequence[ACCEpisodeTrace],
    labels: Sequence[str],
    config: ACCConfig | None = None,
    title: str = "",
) -> Figure:
    """Episode traces side by side, one column per trace and one row per panel of :data:`PANELS`.

    Rows share their y axis, so the columns compare at a glance. A bare matplotlib ``Figure``
    (no pyplot): the caller's backend is left alone.

    Args:
        traces: the episodes, e.g. a policy's and the oracle's on the same scenario.
        labels: a column title for each (the return is appended).
        config: the task (for ``d_safe``, ``v_min``, ``v_max``, the weights); default nominal.
        title: the figure's title.

    Examples:
        >>> from torchrl_srpo.envs.acc.oracle import sample_scenarios
        >>> trace = trace_acc_episode(sample_scenarios(num_episodes=1, seed=0), policy=lambda o: o[:, :1])
        >>> len(plot_acc_episodes([trace, trace], ["a", "b"]).axes)  # 4 panels x 2 columns
        8
    """
    from matplotlib.figure import Figure

    if len(traces) != len(labels) or not traces:
        raise ValueError(f"plot_acc_episodes: {len(traces)} traces and {len(labels)} labels (need as many, >= 1)")
    config = ACCConfig() if config is None else config
    fig = Figure(figsize=(5.0 * len(traces), 9.0))
    axes = fig.subplots(len(PANELS), len(traces), sharex=True, sharey="row", squeeze=False)
    for column, (trace, label) in enumerate(zip(traces, labels)):
        state_time = torch.arange(trace.steps + 1) * trace.dt
        step_time = state_time[1:]
        gap_ax, speed_ax, accel_ax, reward_ax = axes[:, column]
        outcome = ", collision" if trace.collided else ""
        gap_ax.set_title(f"{label}: return {trace.episode_return:.2f}{outcome}")

        gap_ax.axhspan(min(0.0, float(trace.gap.min())), config.safe_distance, color="tab:red", alpha=0.08)
        gap_ax.axhline(config.safe_distance, color="tab:red", linestyle="--", label="$d_{safe}$")
        if not torch.equal(trace.measured_gap, trace.gap[:-1]):
            gap_ax.plot(state_time[:-1], trace.measured_gap, color="0.6", linewidth=0.8, label="measured gap")
        gap_ax.plot(state_time, trace.gap, color="tab:blue", label="gap")
        gap_ax.set_ylabel("gap [m]")

        speed_ax.axhspan(config.min_speed, config.max_speed, color="tab:green", alpha=0.12,
                         label="[$v_{min}$, $v_{max}$]")
        speed_ax.plot(state_time, trace.ego_speed, color="tab:blue", label="ego")
        speed_ax.plot(state_time, trace.lead_speed, color="tab:orange", label="lead")
        speed_ax.set_ylabel("speed [m/s]")

        accel_ax.axhline(0.0, color="0.7", linewidth=0.8)
        accel_ax.plot(step_time, trace.acceleration, color="tab:blue", label="ego (commanded)")
        accel_ax.plot(step_time, trace.lead_acceleration, color="tab:orange", linewidth=0.8, label="lead")
        accel_ax.set_ylabel("acceleration [m/s²]")

        reward_ax.plot(step_time, trace.safety, color="tab:red", label="$R_{safety}$")
        reward_ax.plot(step_time, trace.efficiency, color="tab:green", label=r"$\alpha R_{eff}$")
        reward_ax.plot(step_time, trace.comfort, color="tab:purple", label=r"$\beta R_{comfort}$")
        reward_ax.set_ylabel("reward term")
        reward_ax.set_xlabel("time [s]")
        for ax in axes[:, column]:
            ax.grid(alpha=0.3)
    for ax in axes[:, 0]:
        ax.legend(loc="best", fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


@dataclass
class ACCEpisodeFigure:
    """A written episode figure.

    Attributes:
        path: the PNG.
        policy: the policy's trace.
        oracle: the oracle's trace on the same scenario.
    """

    path: Path
    policy: ACCEpisodeTrace
    oracle: ACCEpisodeTrace


def write_acc_episode_figure(
    policy: Policy,
    scenario: ACCScenario,
    path: str | Path,
    *,
    config: ACCConfig | None = None,
    label: str = "policy",
    title: str = "",
    oracle_iterations: int = 200,
    oracle_actions: torch.Tensor | None = None,
) -> ACCEpisodeFigure:
    """Draws ``policy`` beside the oracle on the one episode of ``scenario`` and writes the PNG.

    The oracle is solved on this episode alone (its per-episode optimisation does not depend
    on the other episodes of a batch), unless its actions are given: several policies drawn
    on one scenario can share one solve (a few seconds).

    Args:
        policy: observation -> action (e.g. :func:`~torchrl_srpo.eval.acc.actor_as_policy` of an actor).
        scenario: a one-episode scenario.
        path: where the PNG goes (folders are created).
        config: the task the scenario was drawn from (for the reference lines).
        label: the policy's column title.
        title: the figure's title.
        oracle_iterations: Adam steps of the oracle.
        oracle_actions: the oracle's actions ``[1, T]`` on ``scenario``
            (:func:`~torchrl_srpo.envs.acc.oracle.oracle_return`), if already solved.

    Examples:
        >>> import tempfile
        >>> from torchrl_srpo.envs.acc.oracle import sample_scenarios
        >>> scenario = sample_scenarios(num_episodes=1, seed=0)
        >>> figure = write_acc_episode_figure(lambda o: -o[:, :1], scenario, Path(tempfile.mkdtemp()) / "ep.png",
        ...                                   oracle_iterations=5)
        >>> figure.oracle.episode_return > figure.policy.episode_return
        True
    """
    if oracle_actions is None:
        oracle_actions = oracle_return(scenario, iterations=oracle_iterations).actions
    policy_trace = trace_acc_episode(scenario, policy=policy)
    oracle_trace = trace_acc_episode(scenario, actions=oracle_actions)
    fig = plot_acc_episodes([policy_trace, oracle_trace], [label, "oracle"], config, title)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    return ACCEpisodeFigure(path, policy_trace, oracle_trace)
