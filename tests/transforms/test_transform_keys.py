"""The SRPO transforms' tensordict keys, set as torchrl's losses set theirs (``_AcceptedKeys``, ``set_keys``)."""
from __future__ import annotations

import copy
import dataclasses
import pickle
import re
from types import SimpleNamespace

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.envs import Compose, TransformedEnv
from torchrl.modules import ValueOperator
from torchrl.objectives.value import GAE

from torchrl_srpo import BoundsShaping, ProbeScoreShaping, RankCreditAssignment, SelfReflectionScore
from torchrl_srpo.envs import ACCEnv
from torchrl_srpo.transforms import AdvantageEstimate, AdversarialPerturbation

GAMMA = 0.9


def reference():
    return SimpleNamespace(j_ref=1.0, sigma_j=2.0)


def critic():
    torch.manual_seed(0)
    return ValueOperator(nn.Linear(3, 1), in_keys=["observation"])


def make(cls):
    """One instance of each keyed transform, with default keys."""
    if cls is SelfReflectionScore:
        return SelfReflectionScore(reference(), gamma=GAMMA)
    if cls is RankCreditAssignment:
        return RankCreditAssignment(lam=1.0, proxy="advantage")
    if cls is ProbeScoreShaping:
        return ProbeScoreShaping(lam=1.0)
    if cls is BoundsShaping:
        return BoundsShaping(r_min=-2.0, r_max=2.0, lam=0.5, gamma=GAMMA, reference_return=0.0, horizon="episode")
    if cls is AdvantageEstimate:
        return AdvantageEstimate(GAE(gamma=GAMMA, lmbda=0.95, value_network=critic()))
    return AdversarialPerturbation(bound=1.0)


ALL = [SelfReflectionScore, RankCreditAssignment, ProbeScoreShaping, BoundsShaping, AdvantageEstimate,
       AdversarialPerturbation]


def batch(first_started: bool = False) -> TensorDict:
    """A [2, 6] batch in which every key a batch transform reads changes the result.

    Trajectory ids split row 0 where the flags do not (a truncation at step 0 inside trajectory 0),
    trajectory 0 began in an earlier batch (``is_init`` False at its first step, unless
    ``first_started``), trajectory 2 ends truncated, and the mask pads the last two steps of row 1.
    """
    reward = torch.tensor([[0.5, -1.0, 1.5, 0.0, 2.0, -0.5], [1.0, 0.25, -0.75, 1.75, 1.25, -1.5]])
    done = torch.zeros(2, 6, dtype=torch.bool)
    done[0, 2] = done[0, 5] = done[1, 5] = True
    truncated = torch.zeros(2, 6, dtype=torch.bool)
    truncated[0, 0] = truncated[1, 2] = True
    is_init = torch.zeros(2, 6, dtype=torch.bool)
    is_init[0, 3] = is_init[1, 0] = is_init[1, 3] = True
    is_init[0, 0] = first_started
    mask = torch.ones(2, 6, dtype=torch.bool)
    mask[1, 4:] = False
    return TensorDict(
        {
            "next": {"reward": reward.unsqueeze(-1), "done": done.unsqueeze(-1), "truncated": truncated.unsqueeze(-1)},
            "collector": {"traj_ids": torch.tensor([[0, 0, 0, 1, 1, 1], [2, 2, 2, 3, 3, 3]]), "mask": mask},
            "is_init": is_init.unsqueeze(-1),
            "advantage": torch.tensor([[0.3, 0.1, -0.2, 0.4, -0.1, 0.2],
                                       [0.0, 0.5, -0.5, 0.1, 0.2, 0.3]]).unsqueeze(-1),
        },
        [2, 6],
    )


# The entries of the batch under other names, and the set_keys call that reads them.
RENAMED_INPUTS = {
    ("next", "reward"): ("next", "cost"),
    ("next", "done"): ("next", "end"),
    ("next", "truncated"): ("next", "cut"),
    ("collector", "traj_ids"): "ids",
    ("collector", "mask"): ("pad", "valid"),
    "is_init": "start",
    "advantage": ("adv", "env"),
}
TRAJECTORY_KEYS = dict(done=[("next", "end"), ("next", "cut")], traj_ids="ids", mask=("pad", "valid"))


def renamed(td: TensorDict, mapping: dict) -> TensorDict:
    td = td.clone()
    for old, new in mapping.items():
        td.set(new, td.pop(old))
    return td


def assert_renamed_run_matches(default_out, renamed_out, outputs: dict):
    for default_key, renamed_key in outputs.items():
        torch.testing.assert_close(renamed_out.get(renamed_key), default_out.get(default_key), msg=str(renamed_key))
        assert default_key not in renamed_out.keys(True, True), default_key


def test_batch_makes_every_optional_key_matter():
    # Guards the tests below: dropping any optional entry changes the scores, so a transform
    # that kept reading the default name would not reproduce the default run.
    def outputs(td):
        td = SelfReflectionScore(reference(), gamma=GAMMA)(td)
        return torch.cat([td["srpo_return"], td["srpo_score"], td["srpo_valid"].float()], -1)

    default = outputs(batch())
    for key in [("collector", "traj_ids"), ("collector", "mask"), "is_init", ("next", "truncated")]:
        td = batch()
        td.pop(key)
        assert not torch.equal(outputs(td), default), key


def test_self_reflection_score_reads_and_writes_renamed_keys():
    default_out = make(SelfReflectionScore)(batch())
    score = make(SelfReflectionScore).set_keys(
        reward=("next", "cost"), is_init="start", discounted_return="G", score=("srpo", "g"), valid="ok",
        **TRAJECTORY_KEYS,
    )
    out = score(renamed(batch(), RENAMED_INPUTS))
    assert_renamed_run_matches(default_out, out, {"srpo_return": "G", "srpo_score": ("srpo", "g"), "srpo_valid": "ok"})
    assert score.in_keys == [("next", "cost")]
    assert score.out_keys == ["G", ("srpo", "g"), "ok"]
    assert (score.reward_key, score.score_key, score.init_key, score.traj_key) == (("next", "cost"), ("srpo", "g"),
                                                                                   "start", "ids")


def test_rank_credit_reads_and_writes_renamed_keys():
    scored = make(SelfReflectionScore)(batch())
    scored["srpo_valid"] = torch.ones_like(scored["srpo_valid"])  # every step shaped: segmentation matters
    default_out = make(RankCreditAssignment)(scored.clone())
    credit = make(RankCreditAssignment).set_keys(
        reward=("next", "cost"), score="g", valid="ok", advantage=("adv", "env"), weight="w",
        shaped_reward=("next", "my_reward"), **TRAJECTORY_KEYS,
    )
    out = credit(renamed(scored, {**RENAMED_INPUTS, "srpo_score": "g", "srpo_valid": "ok"}))
    assert_renamed_run_matches(default_out, out, {"srpo_weight": "w", ("next", "shaped_reward"): ("next", "my_reward")})
    assert credit.in_keys == [("next", "cost"), "g", "ok"]
    assert credit.out_keys == ["w", ("next", "my_reward")]
    assert credit.advantage_key == ("adv", "env") and credit.shaped_reward_key == ("next", "my_reward")


def test_bounds_shaping_reads_and_writes_renamed_keys():
    default_out = make(BoundsShaping)(batch())
    bounds = make(BoundsShaping).set_keys(reward=("next", "cost"), shaped_reward="bounded", **TRAJECTORY_KEYS)
    out = bounds(renamed(batch(), RENAMED_INPUTS))
    assert_renamed_run_matches(default_out, out, {("next", "shaped_reward"): "bounded"})
    assert (bounds.in_keys, bounds.out_keys) == ([("next", "cost")], ["bounded"])


def probe_write_batch() -> TensorDict:
    """``batch`` with the starts flagged so that ids and ``is_init`` decide which stored trajectories are complete."""
    td = batch(first_started=True)
    td["is_init"][0, 3] = False
    return td


def test_probe_shaping_reads_and_writes_renamed_keys():
    probe = make(SelfReflectionScore)(batch())
    default = make(ProbeScoreShaping)
    default.observe_probe(probe)
    default_out = default(default.inv(probe_write_batch()))
    shaping = make(ProbeScoreShaping).set_keys(
        reward=("next", "cost"), positive_weight="w+", negative_weight="w-", shaped_reward=("next", "my_reward"),
        score="g", valid="ok", is_init="start", **TRAJECTORY_KEYS,
    )
    shaping.observe_probe(renamed(probe, {**RENAMED_INPUTS, "srpo_score": "g", "srpo_valid": "ok"}))
    assert float(shaping.probe_score) == float(default.probe_score) != 0.0
    out = shaping(shaping.inv(renamed(probe_write_batch(), RENAMED_INPUTS)))
    assert_renamed_run_matches(default_out, out, {"srpo_weight_pos": "w+", "srpo_weight_neg": "w-",
                                                  ("next", "shaped_reward"): ("next", "my_reward")})
    assert shaping.in_keys == [("next", "cost")]
    assert shaping.out_keys == ["w+", "w-", ("next", "my_reward")]
    assert shaping.probe_keys == ["g", "ok"]


def test_chain_with_renamed_keys_in_compose():
    scored = Compose(make(SelfReflectionScore), make(RankCreditAssignment))(batch())
    chain = Compose(
        make(SelfReflectionScore).set_keys(score="g"),
        make(RankCreditAssignment).set_keys(score="g", shaped_reward=("next", "my_reward")),
    )
    out = chain(batch())
    torch.testing.assert_close(out["next", "my_reward"], scored["next", "shaped_reward"])


def gae_batch() -> TensorDict:
    generator = torch.Generator().manual_seed(1)
    done = torch.zeros(2, 5, 1, dtype=torch.bool)
    done[:, -1] = True
    return TensorDict(
        {
            "observation": torch.randn(2, 5, 3, generator=generator),
            "next": {"observation": torch.randn(2, 5, 3, generator=generator),
                     "reward": torch.randn(2, 5, 1, generator=generator), "done": done, "terminated": done.clone()},
        },
        [2, 5],
    )


def test_advantage_estimate_forwards_keys_to_its_estimator():
    default_out = make(AdvantageEstimate)(gae_batch())
    estimate = make(AdvantageEstimate)
    assert estimate.out_keys == ["advantage", "value_target"]
    assert ("next", "reward") in estimate.in_keys
    assert estimate.set_keys(advantage="env_advantage", value_target="vt", reward="cost") is estimate
    assert estimate.estimator.tensor_keys.advantage == "env_advantage"
    assert estimate.out_keys == ["env_advantage", "vt"]
    assert ("next", "cost") in estimate.in_keys and ("next", "reward") not in estimate.in_keys
    out = estimate(renamed(gae_batch(), {("next", "reward"): ("next", "cost")}))
    assert_renamed_run_matches(default_out, out, {"advantage": "env_advantage", "value_target": "vt"})


def test_advantage_estimate_keeps_its_keys_when_the_estimator_refuses_one():
    estimate = make(AdvantageEstimate)
    before = dataclasses.replace(estimate.tensor_keys)
    with pytest.raises(KeyError, match="nope"):
        estimate.set_keys(advantage="a2", value="nope")  # not an out_key of the critic
    assert estimate.tensor_keys == before
    assert estimate.estimator.tensor_keys.advantage == "advantage"
    assert estimate.out_keys == ["advantage", "value_target"]


def test_adversarial_perturbation_renamed_keys_before_and_in_env():
    foe = AdversarialPerturbation(bound=1.0).set_keys(adversary_reward=("foe", "reward"), adversary_action="u")
    assert (foe.in_keys, foe.out_keys) == (["reward"], [("foe", "reward")])
    env = TransformedEnv(ACCEnv(batch_size=2, seed=0), foe)
    assert ("foe", "reward") in env.observation_spec.keys(True, True)
    assert "u" in env.state_spec.keys(True, True)
    td = env.rollout(3)
    torch.testing.assert_close(td["next", "foe", "reward"], -td["next", "reward"])
    # Renamed inside the env: the cached specs are rebuilt with the new keys.
    foe.set_keys(adversary_reward="enemy_reward")
    assert "enemy_reward" in env.observation_spec.keys(True, True)
    assert ("foe", "reward") not in env.observation_spec.keys(True, True)
    td = env.rollout(3)
    torch.testing.assert_close(td["next", "enemy_reward"], -td["next", "reward"])


@pytest.mark.parametrize("cls", ALL, ids=lambda cls: cls.__name__)
def test_unknown_key_names_it_and_the_accepted_ones(cls):
    transform = make(cls)
    before = dataclasses.replace(transform.tensor_keys)
    accepted = [field.name for field in dataclasses.fields(cls._AcceptedKeys)]
    with pytest.raises(ValueError, match="'rewrd' is not an accepted tensordict key") as info:
        transform.set_keys(reward="fine", rewrd="typo")
    for name in accepted:
        assert repr(name) in str(info.value)
    assert transform.tensor_keys == before  # checked before anything changes


@pytest.mark.parametrize("cls", ALL, ids=lambda cls: cls.__name__)
def test_accepted_keys_documented_with_defaults(cls):
    defaults = cls._AcceptedKeys()
    doc = " ".join(cls._AcceptedKeys.__doc__.split())
    for field in dataclasses.fields(cls._AcceptedKeys):
        documented = re.search(rf" {field.name} \(.*?\): .*? Defaults to ``(.*?)``", doc)
        assert documented is not None, field.name
        assert documented.group(1) == repr(getattr(defaults, field.name)).replace("'", '"'), field.name


@pytest.mark.parametrize("value", [3, ["ok", 4], ("a", 1), ()])
def test_bad_key_values_name_the_key(value):
    credit = RankCreditAssignment(lam=1.0)
    with pytest.raises(ValueError, match="'reward'"):
        credit.set_keys(reward=value)
    with pytest.raises(ValueError, match="'done'"):
        credit.set_keys(done=[value])


def test_none_restores_defaults_or_disables_optional_keys():
    score = SelfReflectionScore(reference(), gamma=GAMMA).set_keys(reward="r", traj_ids="ids", is_init="start")
    score.set_keys(reward=None, traj_ids=None, is_init=None, mask=None, done=None)
    assert score.reward_key == ("next", "reward") and score.in_keys == [("next", "reward")]
    assert (score.traj_key, score.init_key, score.mask_key) == (None, None, None)
    assert score.done_keys == (("next", "done"), ("next", "truncated"))
    assert SelfReflectionScore(reference(), gamma=GAMMA, traj_key=None).traj_key is None


def test_single_done_key_and_unravelled_keys():
    credit = RankCreditAssignment(lam=1.0).set_keys(done=("next", "done"), score=("srpo_score",))
    assert credit.done_keys == (("next", "done"),)
    assert credit.score_key == "srpo_score" and credit.in_keys[1] == "srpo_score"


def test_constructor_arguments_and_set_keys_agree():
    by_constructor = RankCreditAssignment(
        lam=1.0, in_keys=[("next", "cost"), "g", "ok"], out_keys=["w", ("next", "s")], advantage_key="a",
        done_keys=[("next", "end")], traj_key=None, mask_key="m",
    )
    by_set_keys = RankCreditAssignment(lam=1.0).set_keys(
        reward=("next", "cost"), score="g", valid="ok", weight="w", shaped_reward=("next", "s"), advantage="a",
        done=[("next", "end")], traj_ids=None, mask="m",
    )
    assert by_constructor.tensor_keys == by_set_keys.tensor_keys
    assert (by_constructor.in_keys, by_constructor.out_keys) == (by_set_keys.in_keys, by_set_keys.out_keys)
    probe = ProbeScoreShaping(lam=1.0, probe_keys=["g", "ok"], init_key=None)
    assert probe.tensor_keys == ProbeScoreShaping(lam=1.0).set_keys(score="g", valid="ok", is_init=None).tensor_keys
    adversary = AdversarialPerturbation(1.0, adversary_action_key="u", reward_key="r")
    assert adversary.tensor_keys == AdversarialPerturbation(1.0).set_keys(adversary_action="u", reward="r").tensor_keys


@pytest.mark.parametrize("kwargs", [dict(in_keys=["a", "b"]), dict(out_keys=["w"])])
def test_key_list_lengths_checked(kwargs):
    with pytest.raises(ValueError, match="in_keys|out_keys"):
        RankCreditAssignment(lam=1.0, **kwargs)
    with pytest.raises(ValueError, match="probe_keys"):
        ProbeScoreShaping(lam=1.0, probe_keys=["g"])


def test_keys_are_per_instance_and_survive_copies():
    a, b = RankCreditAssignment(lam=1.0), RankCreditAssignment(lam=1.0)
    a.set_keys(weight="w")
    assert b.weight_key == "srpo_weight" and RankCreditAssignment.default_keys().weight == "srpo_weight"
    for copied in (copy.deepcopy(a), a.clone(), pickle.loads(pickle.dumps(a))):
        assert copied.weight_key == "w" and copied.out_keys == a.out_keys
        copied.set_keys(weight="other")
        assert a.weight_key == "w"


def test_state_dict_unaffected_by_keys():
    default = RankCreditAssignment(lam=1.0, max_shaping_advantage_multiple=0.5)
    keyed = RankCreditAssignment(lam=1.0, max_shaping_advantage_multiple=0.5).set_keys(
        reward=("next", "cost"), shaped_reward=("next", "my_reward"), advantage="adv")
    keyed(renamed(make(SelfReflectionScore)(batch()), {("next", "reward"): ("next", "cost"), "advantage": "adv"}))
    assert list(keyed.state_dict()) == list(default.state_dict())
    default.load_state_dict(keyed.state_dict())  # a checkpoint loads whatever the keys
    for name, value in keyed.state_dict().items():
        assert torch.equal(default.state_dict()[name], value), name
    assert int(default.advantage_scale_count) == 1
    assert default.shaped_reward_key == ("next", "shaped_reward")
    keyed.load_state_dict(RankCreditAssignment(lam=1.0, max_shaping_advantage_multiple=0.5).state_dict())
    assert keyed.shaped_reward_key == ("next", "my_reward")  # loading a state leaves the keys alone
    probe = ProbeScoreShaping(lam=1.0).set_keys(score="g")
    assert list(probe.state_dict()) == ["probe_score", "num_probes"]


def test_advantage_estimate_needs_a_value_estimator():
    with pytest.raises(TypeError, match="torchrl value estimator"):
        AdvantageEstimate(lambda td: td)
