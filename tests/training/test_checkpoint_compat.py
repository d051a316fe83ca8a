"""Run directories written by earlier versions of the package still load, evaluate and resume.

``tests/data/ppo_srpo_run_v0`` is a one-iteration PPO+SRPO run written before the policy's
state-independent scale became tensordict's ``AddStateIndependentNormalScale`` (its checkpoint
names the parameter ``log_std`` and the mean network ``loc_net``).
"""
from __future__ import annotations

import math
import shutil
from pathlib import Path

import pytest
import torch

from recipe_helpers import read_rows
from torchrl_srpo.recipes import ppo_srpo
from torchrl_srpo.training.checkpoints import load_run
from torchrl_srpo.training.run import read_checkpoint

OLD_RUN = Path(__file__).resolve().parents[1] / "data" / "ppo_srpo_run_v0"


def test_an_old_checkpoint_rebuilds_the_same_policy(tmp_path):
    run_dir = shutil.copytree(OLD_RUN, tmp_path / "run")
    saved = read_checkpoint(OLD_RUN / "checkpoint.pt", upgrade=False)["state"]["actor"]
    assert "module.0.module.log_std" in saved  # the old format, as written then
    actor = load_run(run_dir).actor
    params = dict(actor.named_parameters())
    scale = next(value for name, value in params.items() if name.endswith("state_independent_scale"))
    assert torch.equal(scale, saved["module.0.module.log_std"])
    weights = [value for name, value in params.items() if name.endswith("0.0.weight")]
    assert len(weights) == 1 and torch.equal(weights[0], saved["module.0.module.loc_net.0.weight"])


def test_an_old_run_resumes(tmp_path):
    run_dir = shutil.copytree(OLD_RUN, tmp_path / "run")
    before = read_rows(run_dir)
    ppo_srpo.main([f"resume={run_dir}", "collector.total_frames=800", "run.progress=false"])
    rows = read_rows(run_dir)
    assert len(before) == 1 and len(rows) == 2 and rows[0] == before[0]
    assert all(math.isfinite(float(rows[-1][key])) for key in ("loss_objective", "loss_critic"))
    old_optimizer = read_checkpoint(OLD_RUN / "checkpoint.pt", upgrade=False)["state"]["optimizer"]["state"]
    assert old_optimizer[0]["exp_avg"].shape == (1,)  # log_std came first in the old parameter order
    resumed = read_checkpoint(run_dir / "checkpoint.pt")["state"]
    assert any(key.endswith("state_independent_scale") for key in resumed["actor"])  # saved in the new format
    srpo = resumed["srpo"]  # the reference and the shaping chain, saved apart then, are one SRPO state now
    assert "reference" not in resumed and "shaping" not in resumed
    assert any(key.startswith("reference.") and key.endswith("state_independent_scale") for key in srpo)
    old_states = read_checkpoint(OLD_RUN / "checkpoint.pt", upgrade=False)["state"]
    assert bool(srpo["reference._initialized"]) and bool(old_states["reference"]["_initialized"])
    assert int(srpo["credit.reward_scale_count"]) >= int(old_states["shaping"]["transforms.1.reward_scale_count"])


def test_optimizer_state_of_the_wrong_shape_is_refused(tmp_path):
    from torchrl_srpo.training.experiment import _check_optimizer_state

    param = torch.nn.Parameter(torch.zeros(3))
    optimizer = torch.optim.Adam([param])
    optimizer.state[param] = {"step": torch.tensor(1.0), "exp_avg": torch.zeros(2), "exp_avg_sq": torch.zeros(3)}
    with pytest.raises(ValueError, match="'exp_avg' of parameter 0 has shape \\[2\\]"):
        _check_optimizer_state(optimizer)
