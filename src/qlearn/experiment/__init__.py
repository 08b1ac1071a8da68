"""Run folders: resolved config, metrics (CSV, TensorBoard), checkpoints and figures."""
