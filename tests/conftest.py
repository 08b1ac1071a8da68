import os

# Keep test compilations out of the user's cache and off extra threads.
os.environ.setdefault("QLEARN_CACHE_DIR", "")
