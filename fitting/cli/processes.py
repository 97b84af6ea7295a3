"""`viscoimpact simulate` over several processes (jax.distributed): the launch options, each
process's share of the CSV rows, and what a lost process turns into (docs/batches.md, "Several
processes")."""

from __future__ import annotations

import dataclasses
import functools
import os
import sys

import jax

from viscoimpact_jax import _distributed

from .common import UsageError

ENV = {
    "coordinator": "VISCOIMPACT_COORDINATOR",
    "num_processes": "VISCOIMPACT_NUM_PROCESSES",
    "process_id": "VISCOIMPACT_PROCESS_ID",
}


class ProcessGroupError(RuntimeError):
    """Another process of the run failed or lost contact: printed as one line, exit code 5, no
    output file."""


@dataclasses.dataclass(frozen=True)
class Processes:
    """This process's place in the run: ``index`` of ``count`` (0 of 1 without jax.distributed)."""

    index: int = 0
    count: int = 1

    def share(self, chunk_rows: int) -> tuple[int, int]:
        """(global rows per chunk, rows per process per chunk): each chunk of the CSV is split into
        ``count`` equal consecutive parts, part p read by process p, so the gathered results come in
        row order."""
        per_process = -(-int(chunk_rows) // self.count)
        return per_process * self.count, per_process


def add_arguments(p) -> None:
    g = p.add_argument_group("several processes (jax.distributed; docs/batches.md)")
    g.add_argument(
        "--distributed",
        action="store_true",
        help="join a multi-process run that JAX detects from the environment (SLURM, Open MPI)",
    )
    g.add_argument(
        "--coordinator",
        metavar="HOST:PORT",
        default=None,
        help=f"address of process 0's coordinator (or ${ENV['coordinator']})",
    )
    g.add_argument(
        "--num-processes",
        type=int,
        default=None,
        help=f"processes in the run (or ${ENV['num_processes']})",
    )
    g.add_argument(
        "--process-id",
        type=int,
        default=None,
        help=f"this process, 0-based (or ${ENV['process_id']})",
    )
    g.add_argument(
        "--heartbeat-timeout",
        type=int,
        default=100,
        metavar="S",
        help="seconds without a heartbeat before a process counts as lost (default 100)",
    )


def _setting(args, name):
    value = getattr(args, name)
    if value is None and os.environ.get(ENV[name]):
        value = os.environ[ENV[name]]
    return value


def start(args) -> Processes:
    """Initialize jax.distributed when the options or environment ask for it (before any JAX
    computation)."""
    explicit = {k: _setting(args, k) for k in ENV}
    if not args.distributed and all(v is None for v in explicit.values()):
        return Processes()
    if not args.distributed and any(v is None for v in explicit.values()):
        missing = ", ".join("--" + k.replace("_", "-") for k, v in explicit.items() if v is None)
        raise UsageError(
            "a multi-process run needs --coordinator, --num-processes and --process-id; missing "
            f"{missing}"
        )

    try:
        n = None if explicit["num_processes"] is None else int(explicit["num_processes"])
        i = None if explicit["process_id"] is None else int(explicit["process_id"])
    except ValueError as e:
        raise UsageError(f"--num-processes and --process-id take integers: {e}") from None
    if n is not None and not (n >= 1 and i is not None and 0 <= i < n):
        raise UsageError(f"--process-id must lie in [0, {n - 1}] for --num-processes {n}, got {i}")
    coordinator = explicit["coordinator"]
    if coordinator is not None:
        check_coordinator(coordinator)
    if not args.heartbeat_timeout >= 1:
        raise UsageError(f"--heartbeat-timeout must be >= 1 s, got {args.heartbeat_timeout}")
    try:
        _distributed.initialize(
            explicit["coordinator"],
            n,
            i,
            heartbeat_timeout_s=args.heartbeat_timeout,
            on_lost=functools.partial(_exit_lost, i, n),
        )
    # a peer that never joined within the timeout, an unreachable coordinator
    except Exception as e:
        text = (
            str(e).splitlines()[0][:300]
            if str(e) and "bad_cast" not in str(e)
            else "not every process joined"
        )
        raise ProcessGroupError(
            f"process {i} of {n}: the run could not start within --heartbeat-timeout "
            f"{args.heartbeat_timeout} s ({text}); no output was written"
        ) from None
    return Processes(jax.process_index(), jax.process_count())


def _exit_lost(index, count, why) -> None:
    """Called from the distributed runtime's heartbeat thread when a peer is lost: the one line,
    exit 5 (no exception can reach the main thread, which may be blocked in a collective)."""
    print(
        f"viscoimpact: error: process {index} of {count}: another process failed or lost contact "
        f"({why}); "
        "no output was written",
        file=sys.stderr,
        flush=True,
    )
    sys.stdout.flush()
    os._exit(5)


def check_coordinator(text: str) -> None:
    """UsageError unless ``text`` is HOST:PORT with a port in 1-65535 (an IPv6 host in brackets)."""
    host, sep, port = str(text).rpartition(":")
    if (
        not sep
        or not host
        or not port.isdigit()
        or not 1 <= int(port) <= 65535
        or any(c.isspace() for c in host)
    ):
        raise UsageError(f"--coordinator must be HOST:PORT (a port in 1-65535), got {text!r}")


def lost_process(error: BaseException, processes: Processes) -> ProcessGroupError | None:
    """The ProcessGroupError a runtime error of a multi-process run means, or None for another
    error."""
    collective = isinstance(error, (ValueError, RuntimeError)) and any(
        w in str(error).lower()
        for w in ("gloo", "collective", "barrier", "heartbeat", "unavailable", "connection")
    )
    if processes.count == 1 or not (isinstance(error, jax.errors.JaxRuntimeError) or collective):
        return None
    text = str(error).splitlines()[0][:300] if str(error) else type(error).__name__
    return ProcessGroupError(
        f"process {processes.index} of {processes.count}: another process failed or lost "
        f"contact ({text}); no output was written"
    )
