"""Shared pieces of the recipes: configs, builders, run directories."""
