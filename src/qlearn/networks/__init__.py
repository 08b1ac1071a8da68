"""Q-networks."""
