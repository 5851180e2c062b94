"""Errors that every rank raises together.

Under MPI an error raised on some ranks only (rank 0 reading a file, one rank's points
outside a distance map) leaves the others waiting in the next collective call forever. The
one mechanism against that: wrap every fallible step that is not itself collective in
:func:`collective`. Each rank runs the body (often ``if comm.rank == 0: ...``); at the end
all ranks exchange whether theirs failed, and if any did, every rank raises the same
:class:`~femreg_fenicsx.exceptions.FemregError` (the first failing rank's message, its class
where it is one of the package's). The body must not call collective operations itself: a
rank that raised early would skip them.
"""

from __future__ import annotations

from mpi4py import MPI

import contextlib
from collections.abc import Callable, Iterator
from typing import Any, TypeVar

from femreg_fenicsx import exceptions
from femreg_fenicsx.exceptions import FemregError

__all__ = ["collective", "on_rank0"]

T = TypeVar("T")


def _describe(err: BaseException, what: str) -> tuple[str, str]:
    if isinstance(err, FemregError):
        return type(err).__name__, str(err)
    if isinstance(err, OSError) and err.strerror:
        where = f" ({str(err.filename)!r})" if err.filename else ""
        return "FemregError", f"{what}: {err.strerror}{where}"
    return "FemregError", f"{what}: {type(err).__name__}: {err}"


def _rebuild(kind: str, message: str) -> FemregError:
    cls = getattr(exceptions, kind, FemregError)
    if not (isinstance(cls, type) and issubclass(cls, FemregError)):
        cls = FemregError
    return cls(message)


@contextlib.contextmanager
def collective(comm: MPI.Comm, what: str) -> Iterator[None]:
    """Run a block on every rank; if it raised anywhere, raise on every rank. Collective.

    Args:
        comm: The communicator whose ranks all enter the block.
        what: What the block does, for the message of a non-package error (e.g. "writing
            'out/result.json'"); package errors keep their own message.

    KeyboardInterrupt and SystemExit pass through unchanged (every rank gets the signal).
    """
    failure: tuple[str, str] | None = None
    cause: BaseException | None = None
    try:
        yield
    except Exception as err:  # noqa: BLE001  (any error of the block becomes everyone's)
        failure, cause = _describe(err, what), err
    if comm.size == 1:
        if failure is not None:
            raise _rebuild(*failure) from cause
        return
    failures = comm.allgather(failure)
    first = next((f for f in failures if f is not None), None)
    if first is not None:
        raise _rebuild(*first) from cause


def on_rank0(comm: MPI.Comm, what: str, fn: Callable[..., T], *args: Any, **kwargs: Any) -> T:
    """``fn(*args, **kwargs)`` on rank 0, its result broadcast; an error there is raised on
    every rank (see :func:`collective`). Collective."""
    result = None
    with collective(comm, what):
        if comm.rank == 0:
            result = fn(*args, **kwargs)
    return comm.bcast(result, root=0)
