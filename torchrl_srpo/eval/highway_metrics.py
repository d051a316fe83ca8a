"""Former import path of :mod:`torchrl_srpo.eval.highway` (kept so existing code keeps working)."""
import importlib
import sys

sys.modules[__name__] = importlib.import_module("torchrl_srpo.eval.highway")
