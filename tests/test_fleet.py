"""--scheduler: the per-log work on a Dask cluster gives exactly what local processes give.

A real ``distributed.LocalCluster`` runs in this process (``processes=False``: its two
workers are threads, so an fsspec ``memory://`` store is visible to them as a remote
store would be to a real cluster's workers).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Iterator
from pathlib import Path

import can
import numpy as np
import pytest
from helpers import REFERENCE_CONFIG, T0, write_config

pytest.importorskip("distributed")
fsspec = pytest.importorskip("fsspec")

from distributed import LocalCluster  # noqa: E402

from whonetd.config import load_config  # noqa: E402
from whonetd.errors import ConfigError  # noqa: E402
from whonetd.learn import cluster, dataset  # noqa: E402
from whonetd.learn.train import _read_drives  # noqa: E402
from whonetd.sim import simulate  # noqa: E402


@pytest.fixture(scope="module")
def scheduler() -> Iterator[str]:
    """The address of a two-worker LocalCluster in this process."""
    with LocalCluster(
        n_workers=2, threads_per_worker=1, processes=False, dashboard_address=None
    ) as local:
        yield local.scheduler_address


def write_drive(path: Path, scenario: str, seconds: float, seed: int) -> Path:
    """A simulated drive as a BLF log (reference layout, GNSS on CAN)."""
    f = simulate(scenario, seconds, seed=seed).frames
    with can.BLFWriter(path) as writer:
        for t, i, d in zip(f.t_s, f.ids, f.data, strict=True):
            writer.on_message_received(
                can.Message(
                    timestamp=T0 + float(t),
                    arbitration_id=int(i),
                    data=bytes(d),
                    is_extended_id=False,
                )
            )
    return path


def test_the_dataset_on_a_cluster_equals_the_local_one_paths_and_urls(
    tmp_path: Path, scheduler: str
) -> None:
    config = load_config(write_config(tmp_path / "c.toml", REFERENCE_CONFIG))
    logs: list[cluster.Log] = [
        write_drive(tmp_path / f"d{seed}.blf", scenario, 40.0, seed)
        for seed, scenario in ((1, "town"), (2, "country"), (3, "roundabout"))
    ]
    url = "memory://fleet/d3.blf"
    with fsspec.open(url, "wb") as dst:
        dst.write(Path(logs[2]).read_bytes())
    local = _read_drives(logs, config, False, dataset.log_seconds, workers=1, labels="rts")
    remote = _read_drives(
        [*logs[:2], url], config, False, dataset.log_seconds, labels="rts", scheduler=scheduler
    )
    assert [d.name for d in remote] == ["d1.blf", "d2.blf", "d3.blf"]
    for a, b in zip(local, remote, strict=True):
        for field in dataclasses.fields(a):
            x, y = getattr(a, field.name), getattr(b, field.name)
            if isinstance(x, np.ndarray):
                assert np.array_equal(x, y, equal_nan=True), field.name
            else:
                assert x == y, field.name
    assert sum(int(d.usable.sum()) for d in remote) > 60


def test_whonet_eval_on_a_cluster_writes_the_same_report(tmp_path: Path, scheduler: str) -> None:
    from whonetd.evaluation.evaluate import main

    config = write_config(tmp_path / "c.toml", REFERENCE_CONFIG)
    logs = [str(write_drive(tmp_path / f"e{s}.blf", "country", 100.0, s)) for s in (4, 5)]
    base = ["--config", str(config), "--model", "none", "--no-figures", "--no-progress"]
    assert main([*base, "--out", str(tmp_path / "local"), *logs]) == 0
    assert main([*base, "--out", str(tmp_path / "dask"), "--scheduler", scheduler, *logs]) == 0
    local = json.loads((tmp_path / "local" / "report.json").read_text())
    remote = json.loads((tmp_path / "dask" / "report.json").read_text())
    assert local["results"] and local["results"] == remote["results"]


def test_whonet_sim_corpus_on_a_cluster_is_byte_identical(tmp_path: Path, scheduler: str) -> None:
    from whonetd.sim.cli import main

    tiny = "--seed 3 --hours 0.005 --test-hours 0 --short-per-scenario 1 --short-seconds 8 9"
    args = [*tiny.split(), "--long-seconds", "10", "12"]
    assert main(["--corpus", str(tmp_path / "a"), *args, "--workers", "1"]) == 0
    assert main(["--corpus", str(tmp_path / "b"), *args, "--scheduler", scheduler]) == 0
    files = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*.*"))
    assert len(files) > 10
    for rel in files:
        assert (tmp_path / "a" / rel).read_bytes() == (tmp_path / "b" / rel).read_bytes(), rel


def test_an_unreachable_scheduler_is_one_setup_error() -> None:
    with pytest.raises(ConfigError, match=r"--scheduler tcp://127.0.0.1:9: cannot reach"):
        list(cluster.cluster_map(len, ["x"], "tcp://127.0.0.1:9", desc="", progress=False))
