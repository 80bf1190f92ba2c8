"""Agents over the micropump environments (baselines, CMA-ES, reinforcement learning).

Empty in this release: the environments they drive are not built yet."""
