"""Training across processes. ``apex``: distributed actors, one replay service and one
learner (Horgan et al. 2018), on Ray. Ray is an optional extra (``pip install
'qlearn[ray]'``); ``qlearn.distributed.apex`` is the only module that imports it, and only
when a run starts (its config and validation work without Ray)."""
