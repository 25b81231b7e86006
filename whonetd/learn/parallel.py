"""Many logs read at once: one function over the logs in worker processes, order kept.

The trainer and the evaluator both cut every log into seconds through the pipeline, the
slow part of either; this is the one place that spreads it over local processes or, with
``scheduler``, a Dask cluster (:func:`whonetd.learn.cluster.cluster_map`).
"""

from __future__ import annotations

import multiprocessing
from collections.abc import Callable, Iterator, Sequence
from typing import TypeVar

Item = TypeVar("Item")
Result = TypeVar("Result")


def map_logs(
    func: Callable[[Item], Result],
    items: Sequence[Item],
    workers: int,
    *,
    desc: str,
    progress: bool,
    scheduler: str | None = None,
) -> Iterator[Result]:
    """``func`` of each item, in order: on the Dask cluster at ``scheduler``, else in
    ``workers`` spawned processes (here when 1).

    ``func`` and the items must pickle (a module-level function or a ``functools.partial``
    of one). A progress bar named ``desc`` counts the items done.
    """
    from tqdm import tqdm

    if scheduler is not None:
        from whonetd.learn.cluster import cluster_map

        yield from cluster_map(func, items, scheduler, desc=desc, progress=progress)
        return

    bar = tqdm(total=len(items), desc=desc, unit="log", disable=not progress)
    try:
        if workers <= 1 or len(items) <= 1:
            for item in items:
                yield func(item)
                bar.update(1)
        else:
            with multiprocessing.get_context("spawn").Pool(min(workers, len(items))) as pool:
                for result in pool.imap(func, items):
                    yield result
                    bar.update(1)
    finally:
        bar.close()
