"""The one place qlearn imports Ray, an optional extra (``pip install 'qlearn[ray]'``).

``qlearn.distributed.ray_sweep`` (the Ray executor of ``qlearn sweep``) and
``qlearn.distributed.apex`` (distributed actors) get the module from ``require`` and
start or join Ray through ``connect``, so both read ``--ray-address`` and Ray's
``RAY_ADDRESS`` the same way and both fail in one line when Ray is missing or a cluster
does not answer, and end it with ``shutdown``.

A local instance is not started from this process: ``ray.init`` starts Ray's processes
with ``subprocess`` and a ``preexec_fn``, that is a fork that runs Python in the child,
and a process with JAX's threads must not fork (JAX warns "os.fork() was called ... will
likely lead to a deadlock"). A new interpreter, spawned without a fork that runs Python
(and without JAX), starts Ray's head and keeps it; this process joins it as a client.
"""

from __future__ import annotations

import atexit
import json
import os
import select
import signal
import socket
import subprocess
import sys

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


_LOCAL: dict = {}  # the process hosting this process's local Ray instance
_START_TIMEOUT_S = 300.0
# Ray gives a new node's raylet 30 s to register (a constant in ray._private.node); a
# loaded machine can miss that, and a second try usually makes it.
_START_ATTEMPTS = 3
# The host process: start Ray's head (its processes are this one's children), print the
# address, and keep it until stdin closes (asked to stop, or the parent is gone).
_HOST_CODE = """
import json, sys
import ray
try:
    context = ray.init(include_dashboard=False, **json.loads(sys.argv[1]))
except Exception as error:
    print(json.dumps({"error": f"{type(error).__name__}: {error}"}), flush=True)
    sys.exit(1)
print(json.dumps({"address": context.address_info["gcs_address"]}), flush=True)
sys.stdin.read()
ray.shutdown()
"""


def _start_local(field: str, value, options: dict) -> str:
    """Start a local Ray instance in a new interpreter (``subprocess`` without a
    ``preexec_fn``: vfork/posix_spawn then exec, no Python runs in a forked child);
    returns its address."""
    # The client is another process than the head: Ray's token authentication would
    # refuse it; a local instance this process owns runs without (unless asked for).
    os.environ.setdefault("RAY_AUTH_MODE", "disabled")
    # Its own session: a Ctrl-C at the terminal reaches only the driver, which stops the
    # run and then this host (the host's own KeyboardInterrupt traceback once showed
    # after "qlearn: interrupted").
    for _ in range(_START_ATTEMPTS):
        process = subprocess.Popen([sys.executable, "-c", _HOST_CODE, json.dumps(options)],
                                   stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                   text=True, start_new_session=True)
        ready, _, _ = select.select([process.stdout], [], [], _START_TIMEOUT_S)
        line = process.stdout.readline() if ready else ""
        reply = json.loads(line) if line.startswith("{") else {"error": "no reply"}
        if "address" in reply:
            _LOCAL["process"] = process
            return reply["address"]
        try:  # the host and whatever of Ray it started (its session's process group)
            os.killpg(process.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        process.wait()
        process.stdout.close()
        if "timed out during startup" not in reply["error"]:
            break
    raise ConfigError(field, value, f"cannot start a local Ray instance ({reply['error']})")


def shutdown() -> None:
    """Disconnect from Ray and stop the local instance ``connect`` started, if any."""
    ray = require("ray", "shutdown")
    ray.shutdown()
    process = _LOCAL.pop("process", None)
    if process is None:
        return
    process.stdin.close()  # the host shuts Ray down and exits
    try:
        process.wait(60)
    except subprocess.TimeoutExpired:
        process.terminate()
        process.wait(10)
    process.stdout.close()


atexit.register(lambda: _LOCAL and shutdown())


def connect(field: str, value, address: str | None = None, log_to_driver: bool = True,
            **local_options) -> bool:
    """Make Ray usable in this process.

    Already initialised: used as it is. Else join ``address`` (or ``$RAY_ADDRESS``), or
    start a local instance with ``local_options`` (``num_cpus``, ...; the dashboard is
    off) in a spawned process (see the module docstring) and join it. Returns True when
    this call connected (the caller ends it with ``shutdown``). A cluster that cannot be
    reached is a one-line ConfigError.
    """
    ray = require(field, value)
    if ray.is_initialized():
        return False
    address = address_or_env(address)
    if address:
        check_address(address)
        try:
            ray.init(address=address, log_to_driver=log_to_driver)
        except (ConnectionError, RuntimeError, ValueError) as error:
            lines = str(error).strip().splitlines()
            raise ConfigError("ray_address", address, "cannot connect to a Ray "
                              f"cluster there ({lines[0] if lines else error})") from None
    else:
        ray.init(address=_start_local(field, value, local_options),
                 log_to_driver=log_to_driver)
    return True
