"""Diagnostics the papers used: held-out average Q, over-estimation, evaluation statistics."""
