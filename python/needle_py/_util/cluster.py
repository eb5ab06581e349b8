"""Dask as an executor: a running scheduler by address, or a local cluster of worker processes.

The package's tasks go through :func:`needle_py._util.parallel.run_tasks`, which takes any
``concurrent.futures.Executor``; this module only opens one on Dask (``pip install
".[distributed]"`` in a clone) and closes what it opened. A worker that dies mid-task is replaced and its
tasks rerun by Dask; a task's result depends only on the task, so the rerun changes nothing.
"""

from __future__ import annotations

import logging
import os
import re
import socket
import struct
import time
from collections.abc import Iterator
from concurrent.futures import Executor
from contextlib import ExitStack, contextmanager
from typing import Any

from .arrays import integer
from .extras import require

#: Seconds to wait for a scheduler to answer before giving up (it answers in milliseconds when up).
CONNECT_TIMEOUT_S = 5.0

_ADDRESS = re.compile(r"^[a-z][a-z0-9+.-]*://[^\s:/]+:\d{1,5}$")

#: Most frames a Dask scheduler's first message (its handshake) can have; a service that is not
#: Dask sends text or nothing, whose first 8 bytes read as a frame count far above this.
MAX_HANDSHAKE_FRAMES = 64


def _distributed() -> Any:
    return require("distributed", "distributed", "a Dask cluster")


def check_address(scheduler: Any) -> str:
    """``scheduler`` if it reads as a Dask address (``tcp://host:port``), else ValueError naming it."""
    if not isinstance(scheduler, str) or not _ADDRESS.match(scheduler):
        raise ValueError(f"scheduler: expected an address like tcp://host:8786, got {scheduler!r}")
    return scheduler


def probe_scheduler(scheduler: str, timeout: float) -> None:
    """Check that a Dask scheduler listens at ``tcp://host:port`` before distributed connects to it:
    connect within ``timeout`` s and read the frame count of the handshake a scheduler sends at once
    (Dask's framing: a little-endian u64 count of frames, then their lengths). A service that sends
    nothing (an HTTP server waits for a request) or text (a banner) is a ValueError naming
    ``scheduler`` within ``timeout``, where distributed would hang or try to allocate exabytes.
    Other schemes (tls://, ...) are left to distributed."""
    scheme, _, rest = scheduler.partition("://")
    if scheme != "tcp":
        return
    host, _, port = rest.rpartition(":")
    deadline = time.monotonic() + timeout
    try:
        with socket.create_connection((host, int(port)), timeout=timeout) as sock:
            header = b""
            while len(header) < 8:
                sock.settimeout(max(deadline - time.monotonic(), 1e-3))
                chunk = sock.recv(8 - len(header))
                if not chunk:
                    break
                header += chunk
    except TimeoutError:
        raise ValueError(
            f"scheduler: no Dask scheduler at {scheduler} (it sent no handshake within {timeout:g} s)"
        ) from None
    except OSError as err:
        raise ValueError(f"scheduler: cannot reach {scheduler} ({err})") from None
    if len(header) < 8 or not 1 <= struct.unpack("<Q", header)[0] <= MAX_HANDSHAKE_FRAMES:
        raise ValueError(
            f"scheduler: no Dask scheduler at {scheduler} (the service there does not speak Dask)"
        )


@contextmanager
def dask_executor(
    scheduler: str | None = None, workers: int | None = None, timeout: float | None = None
) -> Iterator[Executor | None]:
    """An executor on Dask for the ``with`` block, or None (this process) when neither is given.

    Parameters
    ----------
    scheduler : str, optional
        Address of a running Dask scheduler, ``tcp://host:port``. Unreachable within ``timeout``
        seconds → ValueError naming ``scheduler``.
    workers : int, optional
        Start a local cluster of this many single-threaded worker processes instead (each sized to
        an equal share of the cores for the core's own threads, unless RAYON_NUM_THREADS is set).
    timeout : float, optional
        Connection timeout, s (default :data:`CONNECT_TIMEOUT_S`).

    Examples
    --------
    >>> with dask_executor(workers=4) as executor:  # doctest: +SKIP
    ...     # (not run as a doctest: 4 worker processes and a 10-minute experiment)
    ...     run_experiment("accuracy", out, executor=executor)
    """
    if scheduler is not None and workers is not None:
        raise ValueError("scheduler: give a scheduler address or a number of workers, not both")
    if scheduler is not None:
        check_address(scheduler)
    if workers is not None:
        integer("workers", workers, minimum=1)
    if scheduler is None and workers is None:
        yield None
        return
    wait = CONNECT_TIMEOUT_S if timeout is None else timeout
    if scheduler is not None:
        probe_scheduler(scheduler, wait)
    distributed = _distributed()
    with ExitStack() as opened:
        if scheduler is not None:
            try:
                client = distributed.Client(scheduler, timeout=wait, set_as_default=False)
            except (OSError, TimeoutError) as err:
                raise ValueError(f"scheduler: cannot reach {scheduler} ({err})") from None
        else:
            assert workers is not None  # neither given returned above
            # The core parallelises each chunk's runs over its own threads: give each worker a
            # share of the cores rather than all of them.
            env = (
                {}
                if "RAYON_NUM_THREADS" in os.environ
                else {"RAYON_NUM_THREADS": str(max(1, (os.cpu_count() or 1) // workers))}
            )
            cluster = opened.enter_context(
                distributed.LocalCluster(
                    n_workers=workers,
                    threads_per_worker=1,
                    processes=True,
                    dashboard_address=None,
                    silence_logs=logging.ERROR,
                    env=env,
                )
            )
            client = distributed.Client(cluster, set_as_default=False)
        opened.callback(client.close)
        yield client.get_executor(pure=False)
