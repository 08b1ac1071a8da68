"""Agents: one algorithm = frozen config (``configs``, no JAX) + pure init / act / update
(``dqn``, ``qt_opt``, ``pqn``); ``registry`` builds the agent of a config."""
