"""The built wheel is the whole package: installed outside the checkout, it runs the main job and a study.

No script of the checkout is copied beside it: the recipes are modules of the package
(``python -m torchrl_srpo.recipes.<name>``), and a study starts its runs the same way.
"""
from __future__ import annotations

import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_an_installed_wheel_runs_the_main_job_and_a_study(tmp_path):
    # built from a copy of what the wheel is made of: a build/ folder of the checkout (setuptools
    # keeps one, with modules since deleted) cannot leak into it, and the checkout is left as it was
    source = tmp_path / "source"
    shutil.copytree(ROOT / "torchrl_srpo", source / "torchrl_srpo", ignore=shutil.ignore_patterns("__pycache__"))
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, source / name)
    dist = tmp_path / "dist"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w", str(dist),
                    str(source)], check=True, capture_output=True)
    (wheel,) = dist.glob("torchrl_srpo-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    modules = {str(path.relative_to(ROOT)) for path in (ROOT / "torchrl_srpo").rglob("*.py")}
    assert {name for name in names if name.endswith(".py")} == modules  # the package's modules, no others
    assert "torchrl_srpo/training/configs/ppo_srpo.yaml" in names
    assert "torchrl_srpo/envs/highway/frame_kernel.cpp" in names
    assert {f"torchrl_srpo/recipes/{name}.py" for name in ("ppo_srpo", "ppo", "sac_srpo", "sac", "rarl", "evaluate",
                                                           "study", "study_report")} <= set(names)

    # a fresh venv that sees this environment's dependencies (torch, torchrl, ...) but not the checkout
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    python = venv / "bin" / "python"
    site = Path(subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                               check=True, capture_output=True, text=True).stdout.strip())
    (site / "dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(site), str(wheel)],
                   check=True, capture_output=True)

    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = {"PATH": "/usr/bin:/bin", "HOME": str(tmp_path)}

    def run(*argv, timeout=600):
        return subprocess.run([str(python), *argv], cwd=elsewhere, env=env, capture_output=True, text=True,
                              timeout=timeout)

    where = run("-c", "import torchrl_srpo; print(torchrl_srpo.__file__)").stdout
    assert where.startswith(str(site)), where

    result = run("-m", "torchrl_srpo.recipes.ppo_srpo", "env.num_envs=2", "collector.total_frames=400",
                 "eval.episodes=2", "eval.oracle_episodes=0", "run.progress=false", f"run.root={tmp_path / 'runs'}")
    assert result.returncode == 0, result.stderr[-2000:]
    assert "PPO+SRPO on acc: 400 frames, 1 iterations" in result.stdout
    assert len(list((tmp_path / "runs").glob("ppo_srpo-acc-seed0-*/checkpoint.pt"))) == 1

    # a tiny study: each run is its own `python -m torchrl_srpo.recipes.<module>` process, then the
    # evaluation and the report, all from the installed package
    result = run("-m", "torchrl_srpo.recipes.study", "acc", f"root={tmp_path / 'studies'}", "seeds=0",
                 "methods=srpo,ppo", "episodes=2", "oracle_episodes=0", "render_episodes=0", "report_reps=20",
                 "env.num_envs=2", "env.acc.horizon=50", "collector.total_frames=200", "eval.episodes=2",
                 "eval.oracle_episodes=0", "run.progress=false")
    assert result.returncode == 0, result.stderr[-3000:]
    study = tmp_path / "studies" / "acc"
    for name in ("srpo-seed0/summary.json", "ppo-seed0/summary.json", "eval.csv", "report/report.md"):
        assert (study / name).is_file(), name
    report = (study / "report" / "report.md").read_text()
    assert "PPO+SRPO vs PPO" in report  # the reference read from study.json's command, as from a checkout's
    assert f"python -m torchrl_srpo.recipes.study acc root={tmp_path / 'studies'}" in report  # the command as run
    assert sorted(path.name for path in elsewhere.iterdir()) == []  # no script copied in, nothing left behind
