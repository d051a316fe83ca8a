"""The built wheel is the whole package: installed outside the checkout, it runs the main job."""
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
def test_an_installed_wheel_runs_the_main_job(tmp_path):
    dist = tmp_path / "dist"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w", str(dist),
                    str(ROOT)], check=True, capture_output=True)
    (wheel,) = dist.glob("torchrl_srpo-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert "torchrl_srpo/training/configs/ppo_srpo.yaml" in names
    assert "torchrl_srpo/envs/highway/frame_kernel.cpp" in names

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
    script = shutil.copy(ROOT / "recipes" / "ppo_srpo.py", elsewhere / "ppo_srpo.py")
    env = {"PATH": "/usr/bin:/bin", "HOME": str(tmp_path)}
    where = subprocess.run([str(python), "-c", "import torchrl_srpo; print(torchrl_srpo.__file__)"], cwd=elsewhere,
                           env=env, check=True, capture_output=True, text=True).stdout
    assert where.startswith(str(site)), where
    result = subprocess.run(
        [str(python), str(script), "env.num_envs=2", "collector.total_frames=400", "eval.episodes=2",
         "eval.oracle_episodes=0", "run.progress=false", f"run.root={tmp_path / 'runs'}"],
        cwd=elsewhere, env=env, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-2000:]
    assert "PPO+SRPO on acc: 400 frames, 1 iterations" in result.stdout
    assert len(list((tmp_path / "runs").glob("ppo_srpo-acc-seed0-*/checkpoint.pt"))) == 1
