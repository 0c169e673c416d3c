"""A Ray cluster for work split into independent tasks (`skyloc benchmark --ray`, `skyloc prior --ray`).

Ray is the optional `ray` extra: it is imported here only when an address is given, so the core never needs it.
"""

from __future__ import annotations

import contextlib
import socket
from typing import Any, Iterator

from skyloc.errors import SkylocError


def why(exc: BaseException) -> str:
    return str(exc) if isinstance(exc, SkylocError) else f"{type(exc).__name__}: {exc}"


def listening(address: str) -> bool:
    """False when `address` is host:port and nothing accepts a connection there within 5 s."""
    host, _, port = address.removeprefix("ray://").rpartition(":")
    if not host or not port.isdigit():
        return True  # "auto" and the like: Ray resolves those itself
    try:
        socket.create_connection((host, int(port)), timeout=5).close()
    except OSError:
        return False
    return True


@contextlib.contextmanager
def connected(address: str) -> Iterator[Any]:
    """The `ray` module, connected to the cluster at `address` until the block ends; one clear error when Ray is
    not installed or nothing answers there."""
    try:
        import ray
    except ModuleNotFoundError:
        raise SkylocError("--ray needs Ray: pip install 'skyloc[ray]'") from None
    if not listening(address):  # ray.init retries an address where nothing listens for minutes
        raise SkylocError(f"--ray {address}: cannot connect (nothing listens there)")
    try:
        ray.init(address=address, log_to_driver=True)
    except Exception as exc:
        raise SkylocError(f"--ray {address}: cannot connect ({why(exc)})") from None
    try:
        yield ray
    finally:
        ray.shutdown()
