"""A comparison's grid on a Dask cluster (``amadeo compare --dask ADDRESS|local``).

Each (patient, controller) batch of seeds is one task, the same function a local run
calls (``amadeo_tui.compare.batch_values``), so the figures are the same bit for bit
whichever worker runs it. ``local`` starts a ``LocalCluster`` of worker processes
(one thread each) that end when this process ends, SIGKILL included: Dask's workers
watch their parent, and each also asks the kernel (``amadeo_tui.lifeline.die_with``).
An address is a running scheduler's (``tcp://host:8786``); its workers need this
package installed (patients are read here and sent), and a policy's file at the same
absolute path (each worker loads it).
"""

from __future__ import annotations

import contextlib
import logging
import os
from collections.abc import Callable, Iterator, Sequence
from typing import Any

from amadeo_console.tui import lifeline
from amadeo_console.tui.sessions import SetupError

CONNECT_TIMEOUT_S = 10.0
"""How long to try to reach a scheduler before giving up, s."""


def _imports() -> tuple[Any, Any, Any]:
    try:
        from distributed import Client, LocalCluster, as_completed
    except ImportError:
        raise SetupError(
            "--dask needs dask.distributed: pip install 'amadeo-console[dask]'"
        ) from None
    return Client, LocalCluster, as_completed


@contextlib.contextmanager
def client_for(address: str, workers: int | None = None) -> Iterator[Any]:
    """A Dask client of the scheduler at ``address``, or of a new local cluster of
    ``workers`` processes (None: one a CPU) for ``local``. A scheduler that cannot be
    reached is a SetupError (one line)."""
    Client, LocalCluster, _ = _imports()
    if address == "local":
        n = workers or os.cpu_count() or 1
        cluster = LocalCluster(
            n_workers=n,
            threads_per_worker=1,
            processes=True,
            dashboard_address=":0",
            silence_logs=logging.ERROR,
        )
        try:
            with Client(cluster) as client:
                client.run(lifeline.die_with, os.getpid())
                yield client
        finally:
            cluster.close()
        return
    if workers is not None:
        raise SetupError("--dask-workers is for --dask local (a cluster has its own)")
    try:
        client = Client(address, timeout=CONNECT_TIMEOUT_S)
    except (OSError, TimeoutError, ValueError) as exc:
        why = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise SetupError(f"cannot reach the Dask scheduler at {address}: {why}") from None
    with client:
        yield client


def run_grid(
    client: Any,
    function: Callable[..., object],
    tasks: Sequence[tuple[object, ...]],
    progress: Callable[[float], None] | None = None,
) -> list[object]:
    """``function(*task)`` for every task on the cluster, in the tasks' order;
    ``progress(fraction done)`` as each finishes. A task's own one-line error (a
    ValueError: a bad patient or policy) comes as it is; anything else the cluster
    raises (a worker killed, a worker without this package) is a SetupError."""
    *_, as_completed = _imports()
    futures = [client.submit(function, *task, pure=False) for task in tasks]
    try:
        for done, _ in enumerate(as_completed(futures), start=1):
            if progress is not None:
                progress(done / len(futures))
        return client.gather(futures)
    except ValueError:
        raise
    except Exception as exc:  # noqa: BLE001 - the cluster's: one line
        why = str(exc).splitlines()[0] if str(exc) else ""
        raise SetupError(
            f"the Dask cluster failed the grid: {type(exc).__name__}{': ' if why else ''}{why}"
        ) from None
