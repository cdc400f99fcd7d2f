"""Agents and their evaluation: policies, networks, saved agents, the one batched rollout
and the paper's evaluation protocol."""
