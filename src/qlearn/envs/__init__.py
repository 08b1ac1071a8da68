"""Environments: JAX-native probes and GridWorld, and the id registry."""
