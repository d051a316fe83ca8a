"""The README's example runs as written."""
from __future__ import annotations

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_ppo_example_runs():
    text = README.read_text()
    section = text.split("## SRPO in a stock TorchRL PPO loop", 1)[1]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    namespace: dict = {}
    exec(compile(code, "README.md", "exec"), namespace)
    data, reference = namespace["data"], namespace["reference"]
    assert ("next", "shaped_reward") in data.keys(True)
    assert reference.initialized and int(reference.num_steps) == 3
