"""``ray.init`` for the sweep, with a bounded wait and errors that say what to do.

Ray retries an address where no Ray answers for a long time; here an address ``[ray://]host:port`` is first
checked with a plain TCP connection, and the whole attempt is bounded by ``timeout`` seconds.
"""

from __future__ import annotations

import logging
import signal
import socket
import sys
import threading
from types import ModuleType

__all__ = ["RayConnectError", "connect"]

START_HINT = (
    "start a cluster first with `ray start --head` (then --address auto), or leave --address out to "
    "start a local Ray for this sweep only"
)


class RayConnectError(ConnectionError):
    """No Ray cluster could be reached (the message says why and what to do)."""


def _host_port(address: str) -> tuple[str, int] | None:
    """``(host, port)`` of ``[ray://]host:port``, ``None`` for anything else (``auto``, ``local``)."""
    bare = address.removeprefix("ray://")
    host, sep, port = bare.rpartition(":")
    if not sep or not host or not port.isdigit():
        return None
    return host.strip("[]"), int(port)


def connect(ray: ModuleType, address: str | None, timeout: float) -> None:
    """``ray.init(address=address)``; an address other than ``None`` must answer within ``timeout`` s (else a
    :class:`RayConnectError`: refused, unreachable, no answer in time, or Ray's own ``ConnectionError``)."""
    if address is None:  # start a local Ray: no cluster to reach
        ray.init()
        return
    target = _host_port(address)
    if target is not None:
        try:
            socket.create_connection(target, timeout=timeout).close()
        except OSError as error:
            reason = error.strerror or type(error).__name__.lower()
            raise RayConnectError(
                f"cannot reach a Ray cluster at --address {address} ({reason}, within {timeout:g} s): check the "
                f"address and that the cluster is running; {START_HINT}"
            ) from None
    outcome: dict[str, BaseException | None] = {}

    def init() -> None:
        try:
            ray.init(address=address)
            outcome["error"] = None
        except BaseException as error:  # handed to the caller's thread
            outcome["error"] = error

    # Off the main thread ray.init skips its SIGTERM handler (and logs so): set the same one here.
    def quiet(record: logging.LogRecord) -> bool:
        return not str(record.msg).startswith("SIGTERM handler is not set")

    ray_log = logging.getLogger("ray._private.worker")
    ray_log.addFilter(quiet)
    try:
        thread = threading.Thread(target=init, name="ray-connect", daemon=True)
        thread.start()
        thread.join(timeout)
    finally:
        ray_log.removeFilter(quiet)
    if outcome.get("error", 1) is None and threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(signum))
    if thread.is_alive():
        raise RayConnectError(
            f"no Ray cluster answered at --address {address} within {timeout:g} s (--connect-timeout): check the "
            f"address; {START_HINT}"
        )
    error = outcome["error"]
    if isinstance(error, ConnectionError):
        raise RayConnectError(f"cannot connect to Ray at --address {address}: {error}; {START_HINT}") from error
    if error is not None:
        raise error
