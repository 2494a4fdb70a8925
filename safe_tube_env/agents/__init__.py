"""Agents: the full-stack MPC controllers (and, with the ``rl`` extra, SB3 helpers)."""

from safe_tube_env.agents.mpc_agents import MPCAgent, NominalMPCAgent, TubeMPCAgent

__all__ = ["MPCAgent", "NominalMPCAgent", "TubeMPCAgent"]
