"""Per-log work on a Dask cluster (``--scheduler ADDRESS``), for fleets with thousands of drives.

Decoding and labelling a log is independent of every other log, so it scales out as is: the
same function that a local worker process runs (cut a log into seconds, simulate one corpus
file) is mapped over the logs on a ``dask.distributed`` cluster and the results come back in
the logs' order, so the dataset is the same as a local run's. Logs are read where they are:
a path the workers can see (a shared file system), or an fsspec URL (``s3://``, ``gs://``,
``https://``, ``memory://`` ...), which the worker that takes the log copies to its own
temporary directory first, with the ground-truth CSV beside it when there is one.

Needs the ``fleet`` extra: ``pip install 'whonetd[fleet]'`` (dask[distributed], fsspec).
"""

from __future__ import annotations

import contextlib
import shutil
import tempfile
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path, PurePosixPath
from typing import Any, TypeVar
from urllib.parse import urlparse

from whonetd.errors import ConfigError

Item = TypeVar("Item")
Result = TypeVar("Result")
#: A log as given on a command line: a local path, or an fsspec URL kept as its text.
Log = Path | str


def is_url(text: str) -> bool:
    """Whether ``text`` names a log by URL (``scheme://...``) rather than a local path."""
    return "://" in text


def log_argument(text: str) -> Log:
    """argparse ``type`` for logs: a URL stays text (Path would fold its ``//``), else a Path."""
    return text if is_url(text) else Path(text)


def log_name(log: Log) -> str:
    """The file name of a log, local or URL."""
    return PurePosixPath(urlparse(log).path).name if isinstance(log, str) else log.name


def log_stem(log: Log) -> str:
    """The file name of a log without its extension, local or URL."""
    return PurePosixPath(log_name(log)).stem


@contextlib.contextmanager
def local_copy(url: str) -> Iterator[Path]:
    """The log at ``url`` as a local file (and its ``.csv`` beside it, if the store has one)."""
    try:
        import fsspec
    except ImportError:
        raise ConfigError(
            f"{url}: reading logs by URL needs the fleet extra: pip install 'whonetd[fleet]'"
        ) from None
    name = log_name(url)
    with tempfile.TemporaryDirectory(prefix="whonet-log-") as tmp:
        target = Path(tmp) / name
        try:
            with fsspec.open(url, "rb") as src, target.open("wb") as dst:
                shutil.copyfileobj(src, dst)
        except (OSError, ValueError) as err:
            raise ConfigError(f"{url}: cannot read log: {err}") from None
        csv = url[: len(url) - len(PurePosixPath(name).suffix)] + ".csv"
        with (
            contextlib.suppress(OSError, ValueError),
            fsspec.open(csv, "rb") as src,
            target.with_suffix(".csv").open("wb") as dst,
        ):
            shutil.copyfileobj(src, dst)
        yield target


def on_local_file(func: Callable[[Path], Result], log: Log) -> Result:
    """``func(path)`` of a local log, or of a URL's local copy (runs on the worker)."""
    if isinstance(log, str):
        with local_copy(log) as path:
            return func(path)
    return func(log)


def cluster_map(
    func: Callable[[Item], Result],
    items: Sequence[Item],
    scheduler: str,
    *,
    desc: str,
    progress: bool,
) -> Iterator[Result]:
    """``func`` of each item on the Dask cluster at ``scheduler``, results in the items' order.

    ``func`` and the items must pickle (a module-level function or a ``functools.partial``
    of one). A progress bar named ``desc`` counts the items done.

    :raises ConfigError: without the fleet extra, or when the scheduler cannot be reached.
    """
    try:
        from distributed import Client
    except ImportError:
        raise ConfigError(
            f"--scheduler {scheduler}: needs the fleet extra: pip install 'whonetd[fleet]'"
        ) from None
    from tqdm import tqdm

    try:
        client = Client(scheduler, timeout=30, set_as_default=False)
    except (OSError, TimeoutError) as err:
        raise ConfigError(f"--scheduler {scheduler}: cannot reach the cluster: {err}") from None
    bar = tqdm(total=len(items), desc=desc, unit="log", disable=not progress)
    try:
        futures: list[Any] = client.map(func, list(items), pure=False)
        for future in futures:
            yield future.result()
            bar.update(1)
    finally:
        bar.close()
        client.close()
