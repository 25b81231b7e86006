"""The one parallel log reader: the same results, in the same order, with or without workers."""

from __future__ import annotations

from whonetd.learn.parallel import map_logs


def test_map_logs_keeps_the_order_in_and_out_of_process() -> None:
    items = [-5, 3, -1, 0, 7]
    here = list(map_logs(abs, items, 1, desc="t", progress=False))
    spread = list(map_logs(abs, items, 2, desc="t", progress=False))
    assert here == spread == [5, 3, 1, 0, 7]
