"""What every campaign shares: one atomic file writer, one progress bar, one process pool.

The evaluation grids, the fault campaign, the replay corpus, the SIL's own files and the calibration use these,
so that a reader never sees half a file, a bar looks and behaves the same everywhere, and Ctrl-C / SIGTERM end a
campaign the same way (workers ignore SIGINT and finish the run they hold; the coordinator decides).

Standard library only at import (tqdm is imported when a bar is made).
"""

from __future__ import annotations

import json
import multiprocessing
import os
import signal
import sys
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

# -- atomic files ------------------------------------------------------------------------------------------------


def temp_path(path: Path) -> Path:
    """The temporary name :func:`atomic_open` writes ``path`` under: hidden, beside it (``os.replace`` stays on
    one file system), with this process's id (two writers never share one), ending ``.tmp`` (a store can sweep
    what a killed writer left with the glob ``.*.tmp``)."""
    return path.with_name(f".{path.name}.{os.getpid()}.tmp")


@contextmanager
def atomic_open(path: str | os.PathLike[str], mode: str = "w", *, fsync: bool = False,
                **open_kwargs: Any) -> Iterator[IO[Any]]:
    """Open a temporary file beside ``path``; on a clean exit rename it over ``path`` (a reader sees the old file
    or the whole new one, never a part). ``fsync``: flush it to the disk first, for records a resumed campaign
    trusts after a power cut. On an exception the temporary file is removed and ``path`` is untouched."""
    path = Path(path)
    tmp = temp_path(path)
    try:
        with tmp.open(mode, **open_kwargs) as fh:
            yield fh
            if fsync:
                fh.flush()
                os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_text_atomic(path: str | os.PathLike[str], text: str, *, fsync: bool = False) -> Path:
    """``text`` to ``path`` through :func:`atomic_open`; returns ``path``."""
    with atomic_open(path, "w", fsync=fsync) as fh:
        fh.write(text)
    return Path(path)


def write_json_atomic(path: str | os.PathLike[str], obj: Any, *, fsync: bool = False,
                      dumps: Callable[[Any], str] | None = None) -> Path:
    """``obj`` as JSON (``dumps(obj)``, default ``json.dumps(indent=1, allow_nan=False)``) and a newline."""
    text = dumps(obj) if dumps is not None else json.dumps(obj, indent=1, allow_nan=False)
    return write_text_atomic(path, text + "\n", fsync=fsync)


# -- report cells ------------------------------------------------------------------------------------------------


def fmt_cell(x: Any, digits: int = 2, none: str = "–") -> str:
    """A table cell of a campaign's report: a float to ``digits`` decimals, ``none`` for a missing value."""
    if x is None:
        return none
    if isinstance(x, float):
        return f"{x:.{digits}f}"
    return str(x)


# -- progress ----------------------------------------------------------------------------------------------------


def progress_bar(total: float | None, desc: str, *, enabled: bool | None = True, **options: Any) -> Any:
    """A tqdm bar on stderr (stdout stays the command's output). ``enabled=None`` shows it only on a terminal
    (tqdm's own test); ``options`` go to tqdm as they are (``unit``, ``leave``, ``initial``, ``mininterval``...)."""
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, file=sys.stderr, disable=None if enabled is None else not enabled,
                **options)


# -- the run store -----------------------------------------------------------------------------------------------


class RunStore:
    """One JSON record per finished run under ``out/runs/``, written atomically (temporary file, fsync, rename),
    found again by its id and the fingerprint of what made it: a campaign that is run again reuses what it
    already has (``sdhl evaluate``'s grids and ``sdhl campaign``). A run is named by a string or by anything
    with an ``id`` (``hil_sim.campaigns.evaluate.RunSpec``)."""

    def __init__(self, out: Path) -> None:
        from sdhl_runtime.errors import ConfigError

        self.dir = Path(out) / "runs"
        try:
            self.dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ConfigError("--out", f"cannot create {self.dir}: {exc.strerror or exc}") from None
        for stale in self.dir.glob(".*.tmp"):  # left by a writer killed mid-write; never a finished run
            stale.unlink(missing_ok=True)

    def path(self, run: Any) -> Path:
        return self.dir / f"{run if isinstance(run, str) else run.id}.json"

    def load(self, run: Any, fingerprint: str) -> dict[str, Any] | None:
        """The stored record of ``run`` if it is complete and has ``fingerprint``, else None."""
        try:
            record = json.loads(self.path(run).read_text())
        except (OSError, ValueError):
            return None
        if not isinstance(record, dict) or record.get("fingerprint") != fingerprint:
            return None
        return record

    def save(self, record: dict[str, Any]) -> Path:
        """Store ``record`` (its ``id`` names the file)."""
        return write_json_atomic(self.dir / f"{record['id']}.json", record, fsync=True,
                                 dumps=lambda r: json.dumps(r, allow_nan=False, separators=(",", ":")))


# -- the process pool --------------------------------------------------------------------------------------------


def _ignore_sigint() -> None:
    # Ctrl-C reaches the whole process group; the coordinator decides, so a worker finishes the run it holds.
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _init_worker(initializer: Callable[..., None] | None, initargs: tuple) -> None:
    """Every worker ignores SIGINT (the coordinator decides), then runs the caller's initializer."""
    _ignore_sigint()
    if initializer is not None:
        initializer(*initargs)


class ProcessPool:
    """A ``ProcessPoolExecutor`` with ``spawn``ed workers (no fork of a process that may run threads, such as
    tqdm's monitor) that ignore SIGINT. ``with`` closes it (waits for what runs, cancels what has not started)."""

    def __init__(self, workers: int, initializer: Callable[..., None] | None = None, initargs: tuple = ()) -> None:
        self.workers = workers
        self._pool = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                                         initializer=_init_worker, initargs=(initializer, initargs))

    def submit(self, fn: Callable[..., Any], /, *args: Any) -> Future:
        return self._pool.submit(fn, *args)

    def map(self, fn: Callable[[Any], Any], items: Iterable[Any]) -> list[Any]:
        """``[fn(item) for item in items]`` over the workers, in order (for state a worker's ``initializer``
        built once, such as a calibration objective)."""
        return [f.result() for f in [self._pool.submit(fn, item) for item in items]]

    @staticmethod
    def as_completed(futures: Iterable[Future]) -> Iterator[Future]:
        """Each future as it finishes (``concurrent.futures.wait`` in a loop, so Ctrl-C is seen between them)."""
        pending = set(futures)
        while pending:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            yield from done

    def stop(self, futures: Iterable[Future], announce: str | None = None) -> list[Future]:
        """Cancel what has not started; with ``announce`` (a prefix such as ``"sdhl evaluate"``) say so and wait
        for the runs in flight (a second Ctrl-C abandons them). Returns the futures that finished."""
        running = [f for f in futures if not f.cancel()]
        if running and announce is not None:
            print(f"{announce}: finishing {len(running)} run(s) in flight (Ctrl-C again to abandon them)",
                  file=sys.stderr)
            try:
                wait(running)
            except KeyboardInterrupt:
                pass
        return [f for f in running if f.done() and not f.cancelled()]

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)

    def __enter__(self) -> ProcessPool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# -- signals -----------------------------------------------------------------------------------------------------


@contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """Inside the block SIGTERM raises KeyboardInterrupt, so ``kill`` ends a campaign as Ctrl-C does (cancel what
    has not started, write the partial outputs); the previous handler comes back after. Main thread only."""

    def on_term(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, on_term)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)
