"""Replay buffers as pytrees: init / add / sample, usable under jit and vmap."""
