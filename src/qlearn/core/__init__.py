"""Pure math: TD targets, losses, exploration policies and schedules (unbatched; vmap to batch)."""
