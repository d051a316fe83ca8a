"""Training: configs, builders, the recipe registry, the run lifecycle (``Experiment``), reporting.

Layering: ``training`` imports ``eval`` (for the initial and final evaluation), never the
reverse.
"""
