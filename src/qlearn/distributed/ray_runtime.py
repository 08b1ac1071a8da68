"""The one place qlearn imports Ray, an optional extra (``pip install 'qlearn[ray]'``).

``qlearn.distributed.ray_sweep`` (the Ray executor of ``qlearn sweep``) and
``qlearn.distributed.apex`` (distributed actors) get the module from ``require`` and
start or join Ray through ``connect``, so both read ``--ray-address`` and Ray's
``RAY_ADDRESS`` the same way and both fail in one line when Ray is missing or a cluster
does not answer.
"""

from __future__ import annotations

import os
import socket
import warnings

from qlearn.errors import ConfigError

INSTALL = "needs Ray; install it with pip install 'qlearn[ray]'"


def require(field: str, value):
    """The ray module; without it a one-line ConfigError naming ``field`` (the option that
    asked for Ray) and how to install it."""
    try:
        import ray
    except ImportError:
        raise ConfigError(field, value, INSTALL) from None
    return ray


def address_or_env(address: str | None) -> str | None:
    """The cluster to join: ``address``, else ``$RAY_ADDRESS``, else None (local)."""
    return address or os.environ.get("RAY_ADDRESS") or None


def check_address(address: str | None) -> None:
    """A ConfigError for --ray-address when nothing listens at a HOST:PORT (or
    ray://HOST:PORT) address, within 5 s; Ray itself would wait minutes. "auto",
    "local" and None are left to Ray."""
    if not address or address in ("auto", "local"):
        return
    host, _, port = address.removeprefix("ray://").rpartition(":")
    if not host or not port.isdigit():
        raise ConfigError("ray_address", address, "must be HOST:PORT, ray://HOST:PORT, "
                          "auto or local")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=5).close()
    except OSError as error:
        raise ConfigError("ray_address", address, f"no Ray cluster answers there "
                          f"({error.strerror or error})") from None


def connect(field: str, value, address: str | None = None, **local_options) -> bool:
    """Make Ray usable in this process.

    Already initialised: used as it is. Else join ``address`` (or ``$RAY_ADDRESS``), or
    start a local instance with ``local_options`` (``num_cpus``, ``log_to_driver``, ...;
    the dashboard is off). Returns True when this call initialised Ray (the caller shuts
    it down). A cluster that cannot be reached is a one-line ConfigError.
    """
    ray = require(field, value)
    if ray.is_initialized():
        return False
    address = address_or_env(address)
    with warnings.catch_warnings():
        # Ray starts its processes with fork+exec, which is safe beside JAX's threads
        warnings.filterwarnings("ignore", message="os.fork", category=RuntimeWarning)
        if address:
            check_address(address)
            try:
                ray.init(address=address)
            except (ConnectionError, RuntimeError, ValueError) as error:
                lines = str(error).strip().splitlines()
                raise ConfigError("ray_address", address, "cannot connect to a Ray "
                                  f"cluster there ({lines[0] if lines else error})") from None
        else:
            ray.init(include_dashboard=False, **local_options)
    return True
