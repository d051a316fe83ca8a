"""A planner reference for highway-v0: model-predictive control on copies of the live scene.

The highway counterpart of the ACC oracle (:mod:`torchrl_srpo.envs.acc.oracle`): what good
driving reaches on a set of fixed *scenarios* (initial scenes and, adversarially, the
traffic's whole noise realisation, drawn up front), against which learned policies and the
uniform random policy are scored on exactly the same scenarios.

At every agent step :class:`HighwayPlanner` copies each live scene ``C`` times into one
:class:`~torchrl_srpo.envs.highway.batched.BatchedHighwayEnv` (``set_scenes``) and rolls all
candidates out at once for ``horizon`` steps; it executes the first action of the best one and
re-plans (receding horizon). A candidate is a *target lane* (the ego's lane or a neighbour) and
an open-loop sequence of accelerations; its steering is a feedback law that brings the ego to
the target lane's centre (the minimum-norm steering that reaches it in three steps under the
kinematic bicycle model, recomputed from the copied state at every step). The accelerations are
searched by the cross-entropy method: ``samples`` sequences per iteration, each tried in every
target lane; the ``elites`` best refit the Gaussian for the next iteration, the first seeded by
the previous step's plan shifted by one step.

The lookahead scores the **normalised** per-step reward (``HighwayRewardConfig.normalize``: in
[0, 1], 0 on a crash, which ends the rollout) whatever the task's reward, so that a crash is
never worth more than driving on (docs/highway.md, "Normalised reward"); under the raw reward a
short lookahead would prefer a crash whenever the coming steps cost more than ``r_crash``
(closing in on a leader costs up to -30 a step). Its episodes are reported under both rewards.

Exactness: in nominal traffic the other vehicles are deterministic given the scene, so the
lookahead is exact and the executed actions, replayed on highway-env from the same reset,
reproduce the planner's returns (tests/envs/highway/test_highway_planner.py). Under the adversary the
lookahead's traffic noise is ``noise="sampled"`` (default: the planner's own draws,
``noise_samples`` realisations per candidate whose returns it averages: it knows the noise's
law, not its values), ``"known"``
(the scenario's pre-drawn noise for the coming steps: a clairvoyant planner, as the ACC oracle
is of the lead's noise) or ``"none"`` (it plans as if the traffic were noise-free).

Examples:
    >>> config = HighwayConfig(vehicles_count=4, duration=3)
    >>> scenario = sample_highway_scenarios(config, episodes=2, seed=0)
    >>> planned = HighwayPlanner(config, horizon=2, samples=4, iterations=1, elites=2).run(scenario)
    >>> planned.actions.shape, bool((planned.normalized_returns <= 3).all())
    (torch.Size([2, 3, 2]), True)
    >>> random_returns = policy_episodes(random_policy(seed=0), scenario)
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from typing import Callable

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import ExplorationType, set_exploration_type

from torchrl_srpo.envs.highway import simulator as sim
from torchrl_srpo.envs.highway.config import HighwayConfig, task_reward_bounds
from torchrl_srpo.envs.highway.config import REWARD_TERM_NAMES
from torchrl_srpo.envs.highway.batched import BatchedHighwayEnv, HighwayScenes

__all__ = [
    "PLANNER_NOISE_MODES",
    "HighwayPlanner",
    "HighwayScenario",
    "PlannedEpisodes",
    "normalized_score",
    "policy_episodes",
    "random_policy",
    "sample_highway_scenarios",
]

PLANNER_NOISE_MODES = ("sampled", "known", "none")

Policy = Callable[[TensorDictBase], TensorDictBase]


@dataclass
class HighwayScenario:
    """``E`` highway episodes with all their randomness fixed up front.

    Attributes:
        config: the task.
        adversarial: the perturbed test env (``config.adversary``).
        scenes: the ``E`` initial scenes.
        noise: adversarial only: the traffic's noise of every step, ``[steps, draws, E, V, 2]``
            (acceleration [m/s^2], yaw rate [rad/s]; ``draws`` per step as
            :func:`~torchrl_srpo.envs.highway.simulator.noise_draw_count`); ``None`` nominally.
    """

    config: HighwayConfig
    adversarial: bool
    scenes: HighwayScenes
    noise: torch.Tensor | None = None

    @property
    def episodes(self) -> int:
        return self.scenes.batch_size

    @property
    def steps(self) -> int:
        """Agent steps of a whole episode."""
        return self.config.duration * self.config.policy_frequency


def _frames(config: HighwayConfig) -> int:
    return config.simulation_frequency // config.policy_frequency


def _draws(config: HighwayConfig) -> int:
    return sim.noise_draw_count(_frames(config), config.adversary.noise_resampling == "frame")


def sample_highway_scenarios(
    config: HighwayConfig | None = None, episodes: int = 8, *, adversarial: bool = False, seed: int = 0,
    scenes: HighwayScenes | None = None,
) -> HighwayScenario:
    """Draws ``episodes`` scenarios reproducibly from ``seed``: highway-env's spawn (as
    :class:`BatchedHighwayEnv` draws it) and, adversarially, the Gaussian noise of every step.

    Args:
        config: the task; ``None`` gives the paper's.
        episodes: number of episodes ``E`` (ignored if ``scenes`` is given).
        adversarial: the perturbed test env.
        seed: seeds the spawn and the noise.
        scenes: fixed initial scenes instead of sampled ones (e.g. copies of highway-env
            resets, :func:`~torchrl_srpo.envs.highway.alignment.scenes_from_highway_envs`).

    Examples:
        >>> scenario = sample_highway_scenarios(HighwayConfig(), episodes=3, adversarial=True)
        >>> scenario.scenes.num_vehicles, list(scenario.noise.shape)
        (21, [40, 15, 3, 21, 2])
    """
    config = HighwayConfig() if config is None else config
    if scenes is None:
        if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
            raise ValueError(f"sample_highway_scenarios: episodes must be a positive int, got {episodes!r}")
        scenes = BatchedHighwayEnv(config, batch_size=episodes, adversarial=adversarial, seed=seed).scenes
    else:
        vehicles = 1 + (config.adversary.vehicles_count if adversarial else config.vehicles_count)
        if scenes.num_vehicles != vehicles:
            raise ValueError(f"sample_highway_scenarios: scenes have {scenes.num_vehicles} vehicles, the "
                             f"{'adversarial' if adversarial else 'nominal'} task {vehicles}")
        scenes = scenes.to("cpu")
    noise = None
    if adversarial:
        generator = torch.Generator().manual_seed(int(seed) + 1)
        a = config.adversary
        std = torch.tensor([a.acceleration_noise_std, a.yaw_rate_noise_std], dtype=torch.float64)
        steps = config.duration * config.policy_frequency
        shape = (steps, _draws(config), scenes.batch_size, scenes.num_vehicles, 2)
        noise = torch.randn(shape, generator=generator, dtype=torch.float64) * std
    return HighwayScenario(config, bool(adversarial), scenes, noise)


class _StepNoise:
    """``noise_source`` of a :class:`BatchedHighwayEnv`: the scenario's draws of step ``start + k``
    at the env's ``k``-th step, for scene rows ``rows`` (zeros past the episode)."""

    def __init__(self, noise: torch.Tensor, rows: torch.Tensor, start: int = 0) -> None:
        self.noise, self.rows, self.step = noise, rows, start

    def __call__(self, scenes: HighwayScenes, draws: int) -> torch.Tensor:
        step, self.step = self.step, self.step + 1
        if step >= self.noise.shape[0]:
            return torch.zeros(draws, *scenes.x.shape, 2, dtype=scenes.x.dtype)
        return self.noise[step][:, self.rows]


@dataclass
class PlannedEpisodes:
    """Per-episode results of a run on a :class:`HighwayScenario` (tensors of shape ``[E]``).

    Attributes:
        returns: the undiscounted return under the task's reward (raw or normalised, as
            ``config.reward.normalize`` says).
        raw_returns: the return under the paper's raw reward (the six terms' sum).
        normalized_returns: the return under the normalised reward.
        lengths: agent steps until the episode ended (a crash, off-road or the duration).
        crashed: the episode ended in a collision or off the road.
        actions: ``[E, T, 2]`` the actions taken (zeros after the episode's end), in [-1, 1].
        terms: each raw reward term's per-episode sum, by name.
        seconds: wall-clock time of the run.
    """

    returns: torch.Tensor
    raw_returns: torch.Tensor
    normalized_returns: torch.Tensor
    lengths: torch.Tensor
    crashed: torch.Tensor
    actions: torch.Tensor
    terms: dict[str, torch.Tensor]
    seconds: float


def _run(scenario: HighwayScenario, act: Callable[[BatchedHighwayEnv, TensorDict, int, torch.Tensor], torch.Tensor]
         ) -> PlannedEpisodes:
    """Steps the scenario's ``E`` scenes with ``act(env, observation_td, step, alive) -> [E, 2]`` until
    every episode ends; a scene's rewards stop at its first done."""
    start = time.perf_counter()
    config, episodes, steps = scenario.config, scenario.episodes, scenario.steps
    noise = None
    if scenario.adversarial:
        noise = _StepNoise(scenario.noise, torch.arange(episodes))
    env = BatchedHighwayEnv(config, batch_size=episodes, adversarial=scenario.adversarial, noise_source=noise)
    env.set_scenes(scenario.scenes.clone())
    bounds = task_reward_bounds(config)
    alive = torch.ones(episodes, dtype=torch.bool)
    raw = torch.zeros(episodes, dtype=torch.float64)
    normalized = torch.zeros(episodes, dtype=torch.float64)
    lengths = torch.zeros(episodes, dtype=torch.long)
    crashed = torch.zeros(episodes, dtype=torch.bool)
    actions = torch.zeros(episodes, steps, 2)
    term_sums = {name: torch.zeros(episodes, dtype=torch.float64) for name in REWARD_TERM_NAMES}
    # The scenes' own observation, from the env's _reset with nothing to reset (it keeps the scenes).
    # Not through TorchRL's reset(): with an all-False "_reset" it keeps every row of its input
    # tensordict, which holds no observation, and pads it with zeros: the policy's first step
    # would see an empty road with the ego at x = y = 0, standing still.
    observation = env._reset(TensorDict({"_reset": torch.zeros(episodes, 1, dtype=torch.bool)}, [episodes]))
    for step in range(steps):
        action = act(env, observation, step, alive.clone()).to(torch.float32).reshape(episodes, 2)
        out = env.step(observation.set("action", action))["next"]
        for name in REWARD_TERM_NAMES:
            term_sums[name] += torch.where(alive, out["reward_terms", name].squeeze(-1).double(), 0.0)
        terms = torch.stack([out["reward_terms", name].squeeze(-1).double() for name in REWARD_TERM_NAMES]).sum(0)
        ended = env.scenes.crashed[:, 0] | ~sim.on_road(env.scenes)
        raw += torch.where(alive, terms, 0.0)
        normalized += torch.where(alive, sim.normalized_reward(terms, ended, bounds.lower, bounds.upper), 0.0)
        actions[:, step] = torch.where(alive.unsqueeze(-1), action, 0.0)
        lengths += alive.long()
        crashed |= alive & ended
        alive &= ~out["done"].squeeze(-1)
        observation = out.exclude("reward", "done", "terminated", "truncated")
        if not alive.any():
            break
    returns = normalized if config.reward.normalize else raw
    return PlannedEpisodes(returns, raw, normalized, lengths, crashed, actions, term_sums, time.perf_counter() - start)


def policy_episodes(policy: Policy, scenario: HighwayScenario) -> PlannedEpisodes:
    """Runs a TensorDict ``policy`` (reads ``"observation"``, writes ``"action"``; deterministic
    exploration) on every episode of ``scenario``.

    Examples:
        >>> scenario = sample_highway_scenarios(HighwayConfig(vehicles_count=3, duration=2), episodes=2)
        >>> coast = lambda td: td.set("action", torch.zeros(*td.batch_size, 2))
        >>> policy_episodes(coast, scenario).lengths.tolist()
        [2, 2]
    """

    def act(env, td, step, alive):
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            return policy(td.select("observation").clone())["action"]

    return _run(scenario, act)


def random_policy(seed: int = 0) -> Policy:
    """The uniform random policy on [-1, 1]^2, reproducible from ``seed``.

    Examples:
        >>> td = random_policy(0)(TensorDict({"observation": torch.zeros(3, 20)}, [3]))
        >>> td["action"].shape
        torch.Size([3, 2])
    """
    generator = torch.Generator().manual_seed(int(seed))

    def policy(td: TensorDictBase) -> TensorDictBase:
        return td.set("action", torch.rand(*td.batch_size, 2, generator=generator) * 2 - 1)

    return policy


def normalized_score(returns: torch.Tensor | float, planner: torch.Tensor | float, random: torch.Tensor | float) -> float:
    """``(R - R_random) / (R_planner - R_random)`` on batch means (0 = random, 1 = planner);
    NaN where the planner does not beat the random policy (e.g. under the raw reward).

    Examples:
        >>> normalized_score(20.0, 30.0, 10.0)
        0.5
        >>> math.isnan(normalized_score(20.0, -100.0, -10.0))
        True
    """
    mean = lambda x: float(torch.as_tensor(x, dtype=torch.float64).mean())  # noqa: E731
    r, p, q = mean(returns), mean(planner), mean(random)
    return (r - q) / (p - q) if p > q else float("nan")


def lane_steering(scenes: HighwayScenes, target_y: torch.Tensor, policy_frequency: int, lookahead: int = 3) -> torch.Tensor:
    """Steering angle [rad] that brings the ego to ``target_y`` (``[B]``) in ``lookahead`` steps.

    Linearised kinematic bicycle over one held step of ``T = 1 / policy_frequency``: with slip
    angle ``beta`` and lateral error ``e``, ``e' = e + v T psi + (v T + v^2 T^2 / L) beta`` and
    ``psi' = psi + (2 v T / L) beta``. The minimum-norm ``beta`` sequence zeroing ``(e, psi)``
    after ``lookahead`` steps gives this step's ``beta``; ``delta = atan(2 tan beta)``.
    """
    T = 1.0 / policy_frequency
    length = sim.VEHICLE_LENGTH
    error = scenes.y[:, 0].double() - target_y.double()
    heading = scenes.heading[:, 0].double()
    speed = scenes.speed[:, 0].double().clamp(min=1.0)
    drift = speed * T
    b_error = speed * T + speed * speed * T * T / length
    b_heading = 2 * speed * T / length
    # x_n = A^n x_0 + sum_k A^(n-1-k) B beta_k with A = [[1, vT], [0, 1]]
    columns = [torch.stack((b_error + k * drift * b_heading, b_heading), -1) for k in range(lookahead - 1, -1, -1)]
    matrix = torch.stack(columns, -1)  # [B, 2, n]
    free = torch.stack((error + lookahead * drift * heading, heading), -1).unsqueeze(-1)
    gram = matrix @ matrix.transpose(-1, -2)
    beta = (matrix.transpose(-1, -2) @ torch.linalg.solve(gram, -free)).squeeze(-1)[:, 0]
    return torch.atan(2 * torch.tan(beta.clamp(-1.0, 1.0)))


class HighwayPlanner:
    """Receding-horizon cross-entropy planner on :class:`BatchedHighwayEnv` copies of the live scenes.

    Args:
        config: the task (its reward is replaced by the normalised one for the lookahead).
        horizon: lookahead [agent steps].
        samples: acceleration sequences per cross-entropy iteration; each is tried in every
            target lane, so ``samples * (2 lanes + 1)`` rollouts per scene and iteration.
        iterations: cross-entropy iterations per agent step.
        elites: best candidates refitting the acceleration distribution.
        lanes: target lanes within this many lanes of the ego's (on the road).
        initial_std: standard deviation of the accelerations (action units) at each step's
            first iteration.
        min_std: floor of the refitted standard deviation.
        noise: the lookahead's traffic noise under the adversary, one of
            :data:`PLANNER_NOISE_MODES` (see the module docstring).
        noise_samples: ``noise="sampled"``: noise draws each candidate is rolled out under;
            its score is their mean (an estimate of its expected return).
        seed: seeds the candidates (and the sampled noise).
        threads: the batched env's C++ kernel threads.

    Examples:
        >>> planner = HighwayPlanner(HighwayConfig(vehicles_count=3, duration=2), horizon=2, samples=4,
        ...                          iterations=1, elites=2)
        >>> planner.run(sample_highway_scenarios(planner.config, episodes=2)).lengths.tolist()
        [2, 2]
    """

    def __init__(
        self,
        config: HighwayConfig | None = None,
        *,
        horizon: int = 5,
        samples: int = 32,
        iterations: int = 4,
        elites: int = 8,
        lanes: int = 1,
        initial_std: float = 0.15,
        min_std: float = 0.02,
        noise: str = "sampled",
        noise_samples: int = 4,
        seed: int = 0,
        threads: int = 1,
    ) -> None:
        self.config = HighwayConfig() if config is None else config
        for name, value, low in (("horizon", horizon, 1), ("samples", samples, 1), ("iterations", iterations, 1),
                                 ("elites", elites, 1), ("lanes", lanes, 0), ("noise_samples", noise_samples, 1)):
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ValueError(f"HighwayPlanner: {name} must be an int >= {low}, got {value!r}")
        if elites > samples * (2 * lanes + 1):
            raise ValueError(f"HighwayPlanner: elites ({elites}) must be at most samples x target lanes "
                             f"({samples * (2 * lanes + 1)})")
        if not (initial_std > 0 and min_std >= 0):
            raise ValueError(f"HighwayPlanner: initial_std must be > 0 and min_std >= 0, got {initial_std}, {min_std}")
        if noise not in PLANNER_NOISE_MODES:
            raise ValueError(f"HighwayPlanner: noise must be one of {PLANNER_NOISE_MODES}, got {noise!r}")
        self.horizon, self.samples, self.iterations, self.elites, self.lanes = horizon, samples, iterations, elites, lanes
        self.initial_std, self.min_std, self.noise, self.seed, self.threads = initial_std, min_std, noise, seed, threads
        self.noise_samples = noise_samples
        self.model_config = replace(self.config, reward=replace(self.config.reward, normalize=True))
        self._models: dict[tuple, BatchedHighwayEnv] = {}
        a = self.config.adversary
        self._noise_std = torch.tensor([a.acceleration_noise_std, a.yaw_rate_noise_std], dtype=torch.float32)
        self._noise_generator = torch.Generator().manual_seed(int(seed) + 7)

    def _sampled_noise(self, scenes: HighwayScenes, draws: int) -> torch.Tensor:
        """The adversary's Gaussian noise for one lookahead step (drawn in float32: 4x cheaper, and
        only the planner's guess of the noise)."""
        shape = (draws, *scenes.x.shape, 2)
        return (torch.randn(shape, generator=self._noise_generator) * self._noise_std).to(scenes.x.dtype)

    def _replicas(self, scenario: HighwayScenario) -> int:
        return self.noise_samples if scenario.adversarial and self.noise == "sampled" else 1

    @property
    def offsets(self) -> torch.Tensor:
        """Target lanes relative to the ego's: ``[0, -1, 1, -2, 2, ...]`` (staying first)."""
        return torch.tensor([0] + [sign * k for k in range(1, self.lanes + 1) for sign in (-1, 1)])

    def _model(self, batch: int, adversarial: bool) -> BatchedHighwayEnv:
        key = (batch, adversarial)
        if key not in self._models:
            self._models[key] = BatchedHighwayEnv(self.model_config, batch_size=batch, adversarial=adversarial,
                                                  seed=self.seed, threads=self.threads)
        return self._models[key]

    def _rollout(
        self, scenes: HighwayScenes, accelerations: torch.Tensor, target_lanes: torch.Tensor,
        scenario: HighwayScenario, rows: torch.Tensor, step: int,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Scores ``[P, H]`` acceleration sequences in lanes ``[P]`` from scene rows ``rows`` (``[P]``).

        Returns:
            ``(score [P], first steering [P] in action units)``.
        """
        config = self.config
        batch = rows.numel()
        adversarial = scenario.adversarial
        model = self._model(batch, adversarial)
        if adversarial and self.noise == "known":
            model.noise_source = _StepNoise(scenario.noise, rows, start=step)
        elif adversarial and self.noise == "none":
            model.noise_source = lambda s, draws: torch.zeros(draws, *s.x.shape, 2, dtype=s.x.dtype)
        elif adversarial:
            model.noise_source = self._sampled_noise  # the planner's own Gaussian draws
        model.set_scenes(_take(scenes, rows))
        target_y = target_lanes.double() * sim.LANE_WIDTH
        alive = torch.ones(batch, dtype=torch.bool)
        score = torch.zeros(batch, dtype=torch.float64)
        first_steering = None
        td = TensorDict({}, [batch])
        for h in range(accelerations.shape[1]):
            steering = lane_steering(model.scenes, target_y, config.policy_frequency) / config.steering_limit
            steering = steering.clamp(-1, 1).to(torch.float32)
            if first_steering is None:
                first_steering = steering
            td.set("action", torch.stack((accelerations[:, h], steering), -1))
            out = model._step(td)  # the env's own step, without TorchRL's wrapper: it is called H x iterations a step
            score += torch.where(alive, out["reward"].squeeze(-1).double(), 0.0)
            alive &= ~out["done"].squeeze(-1)
            if not alive.any():
                break
        return score, first_steering

    def plan(self, scenes: HighwayScenes, scenario: HighwayScenario, step: int, live: torch.Tensor,
             previous: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """One receding-horizon decision for the ``live`` scenes.

        Args:
            scenes: the ``E`` current scenes.
            scenario: the scenario (its noise, for ``noise="known"``).
            step: the agent step about to be taken.
            live: ``[E]`` scenes still in their episode.
            previous: ``[E, H]`` the previous step's best acceleration sequence (warm start).

        Returns:
            ``(action [E, 2], plan [E, H])``: the first action of each scene's best candidate
            (zeros for the other scenes) and its acceleration sequence.
        """
        episodes, horizon = scenes.batch_size, self.horizon
        lanes_count = self.config.lanes_count
        offsets = self.offsets
        live_rows = live.nonzero().flatten()
        count, options, samples = live_rows.numel(), offsets.numel(), self.samples
        generator = torch.Generator().manual_seed(self.seed * 1_000_003 + step)
        mean = torch.cat((previous[live_rows, 1:], previous[live_rows, -1:]), -1)  # shifted warm start
        std = torch.full_like(mean, self.initial_std)
        ego_lane = scenes.lane[live_rows, 0]
        targets = (ego_lane.unsqueeze(-1) + offsets).clamp(0, lanes_count - 1)  # [n, options]
        best_score = torch.full((count,), -math.inf, dtype=torch.float64)
        best_plan = mean.clone()
        best_steering = torch.zeros(count)
        replicas = self._replicas(scenario)  # noise draws per candidate: its score is their mean
        candidates = samples * options
        for _ in range(self.iterations):
            draws = mean.unsqueeze(1) + std.unsqueeze(1) * torch.randn(count, samples, horizon, generator=generator,
                                                                       dtype=mean.dtype)
            draws[:, 0] = mean  # the current mean is always a candidate
            draws = draws.clamp(-1, 1)
            # every sequence in every target lane (and noise replica): [n, samples, options, replicas, H]
            shape = (count, samples, options, replicas)
            sequences = draws.view(count, samples, 1, 1, horizon).expand(*shape, horizon)
            lanes = targets.view(count, 1, options, 1).expand(shape)
            rows = live_rows.view(-1, 1, 1, 1).expand(shape)
            score, steering = self._rollout(scenes, sequences.reshape(-1, horizon).to(torch.float32), lanes.reshape(-1),
                                            scenario, rows.reshape(-1), step)
            score = score.view(count, candidates, replicas).mean(-1)
            steering = steering.view(count, candidates, replicas)[..., 0]  # the same for every replica
            flat_sequences = sequences[:, :, :, 0].reshape(count, candidates, horizon)
            top_score, top = score.max(-1)
            better = top_score > best_score
            best_score = torch.where(better, top_score, best_score)
            top_sequence = flat_sequences.gather(1, top.view(-1, 1, 1).expand(-1, 1, horizon)).squeeze(1)
            best_plan = torch.where(better.unsqueeze(-1), top_sequence, best_plan)
            best_steering = torch.where(better, steering.gather(1, top.view(-1, 1)).squeeze(1), best_steering)
            elite = score.topk(self.elites, dim=-1).indices
            elite_sequences = flat_sequences.gather(1, elite.unsqueeze(-1).expand(-1, -1, horizon))
            mean = elite_sequences.mean(1)
            std = elite_sequences.std(1).clamp(min=self.min_std) if self.elites > 1 else std.clamp(min=self.min_std)
        action = torch.zeros(episodes, 2)
        action[live_rows, 0] = best_plan[:, 0].to(torch.float32)
        action[live_rows, 1] = best_steering
        plan = previous.clone()
        plan[live_rows] = best_plan.to(previous.dtype)
        return action, plan

    def run(self, scenario: HighwayScenario) -> PlannedEpisodes:
        """Drives every episode of ``scenario`` by receding-horizon planning.

        Returns:
            The :class:`PlannedEpisodes` (``actions`` are the executed ones: replayed on the
            same scenario they reproduce the returns).
        """
        if scenario.config != self.config:
            raise ValueError("HighwayPlanner.run: the scenario's config is not the planner's")
        plan = torch.zeros(scenario.episodes, self.horizon, dtype=torch.float64)

        def act(env, td, step, alive):
            nonlocal plan
            action, plan = self.plan(env.scenes, scenario, step, alive, plan)
            return action

        return _run(scenario, act)


def _take(scenes: HighwayScenes, rows: torch.Tensor) -> HighwayScenes:
    """The scenes at ``rows`` (repeats allowed), as a new :class:`HighwayScenes`."""
    return HighwayScenes(**{name: value[rows] for name, value in vars(scenes).items()})
