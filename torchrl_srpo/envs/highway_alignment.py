"""Former import path of :mod:`torchrl_srpo.envs.highway.alignment` (kept so existing code keeps working)."""
import importlib
import sys

sys.modules[__name__] = importlib.import_module("torchrl_srpo.envs.highway.alignment")
