"""Actors: own environments, act with the newest policy, publish trajectories, evaluate."""
