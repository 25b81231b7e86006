"""whonet-bench: the command runs end to end and its JSON has the contract's keys, sane values.

No wall-clock thresholds: speed is what the benchmark reports, not what a test asserts.
One tiny run (an 8 s simulated drive on a whole bus, live for 2.5 s) is shared by the tests.
"""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from helpers import straight_drive

from whonetd.bench import bench, filtercost, modelstep
from whonetd.bench.context import resolve_config
from whonetd.bench.procfs import rss_mb
from whonetd.core.layout import FEATURES
from whonetd.core.model import Sidecar
from whonetd.run.app import build_corrector, build_pipeline
from whonetd.shell.loaders import load_model

CONTRACT_KEYS = (
    "pipeline_frames_per_s",
    "peer_frames_per_s",
    "latency_p50_ms",
    "latency_p99_ms",
    "cpu_percent_of_core",
    "rss_mb",
    "model_step_us",
)


def _strict_json(text: str) -> dict:
    """Parse JSON refusing NaN and Infinity (not JSON, and a sign of a broken measure)."""

    def refuse(name: str) -> None:
        raise ValueError(f"non-finite number {name} in the JSON")

    return json.loads(text, parse_constant=refuse)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[subprocess.CompletedProcess, dict]:
    out = tmp_path_factory.mktemp("bench") / "bench.json"
    script = shutil.which("whonet-bench")  # the console script, where the package is installed
    command = [script] if script else [sys.executable, "-m", "whonetd.bench.bench"]
    proc = subprocess.run(
        [
            *command,
            "--quick",
            "--tiny",
            "--no-progress",
            "--json",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert proc.returncode == 0, proc.stderr
    return proc, _strict_json(out.read_text(encoding="utf-8"))


def test_json_has_the_contract_keys_with_positive_numbers(tiny_run):
    _proc, result = tiny_run
    for key in CONTRACT_KEYS:
        assert key in result, key
    for key in (
        "pipeline_frames_per_s",
        "peer_frames_per_s",
        "latency_p50_ms",
        "latency_p99_ms",
        "cpu_percent_of_core",
        "peer_cpu_percent_of_core",
        "peer_latency_p50_ms",
        "model_step_us",
        "ratio_pipeline_to_peer",
        "filter_bank_us_per_fix",
        "filter_single_us_per_fix",
    ):
        value = result[key]
        assert isinstance(value, float) and math.isfinite(value) and value > 0, (key, value)
    assert result["latency_p50_ms"] <= result["latency_p99_ms"]
    assert result["ratio_pipeline_to_peer"] == pytest.approx(
        result["pipeline_frames_per_s"] / result["peer_frames_per_s"]
    )


def test_the_log_is_a_whole_bus_with_the_mapped_frames_a_small_share(tiny_run):
    _proc, result = tiny_run
    source = result["source"]
    assert "--bus-traffic 2000" in source["simulated"]
    assert 1500 < source["frames"] / source["log_s"] < 2500
    assert 0.02 < source["mapped_share"] < 0.15
    replay = result["replay"]
    assert replay["whonetd_summary"].startswith("whonetd: replayed ")
    assert f"{source['frames']} frames (0 damaged, 0 undecodable)" in replay["whonetd_summary"]
    assert "whonetd.bench.bare replay" in replay["commands"]["bare"]


def test_rss_has_start_middle_end(tiny_run):
    _proc, result = tiny_run
    for rss in (result["rss_mb"], result["replay"]["whonetd_rss_mb"]):
        assert {"start", "middle", "end", "peak"} <= set(rss)
        assert all(isinstance(rss[k], float) and rss[k] > 0 for k in ("start", "middle", "end"))
        assert rss["peak"] >= max(rss["start"], rss["middle"], rss["end"])


def test_live_runs_account_for_every_frame_and_fix(tiny_run):
    _proc, result = tiny_run
    daemon, bare = result["live"]["daemon"], result["live"]["bare"]
    assert daemon["frames_fed"] > daemon["mapped_fed"] > 0
    assert daemon["bus"]["frames"] == daemon["mapped_fed"]  # software filter: mapped only
    assert daemon["tpv_writes"] == daemon["fixes"] > 0
    assert daemon["server"]["dropped_clients"] == 0
    for name in ("latency_write", "latency_client", "latency_publish"):
        lat = daemon[name]
        assert lat["n"] > 0
        assert 0 < lat["p50_ms"] <= lat["p99_ms"] <= lat["max_ms"]
    # a fix is published, then written to the socket, then read by the client (the write
    # hook stamps just after the write, so the client may read before that stamp)
    assert daemon["latency_write"]["p50_ms"] >= daemon["latency_publish"]["p50_ms"]
    assert daemon["latency_client"]["p50_ms"] >= daemon["latency_publish"]["p50_ms"]
    assert daemon["cpu_idle_percent_of_core"] >= 0
    assert bare["frames_received"] == bare["mapped_fed"] == daemon["mapped_fed"]
    assert bare["receive_latency"]["n"] > 0


def test_json_says_what_was_measured_and_where(tiny_run):
    _proc, result = tiny_run
    assert "slcan" in result["methods"]["live"] and "write hook" in result["methods"]["live"]
    assert result["corrector"] in ("whonet", "physics")
    if result["corrector"] == "physics":
        assert result["model"]["reason"]
    memory = result["in_memory"]
    assert memory["order"][:3] == ["pipeline", "peer", "decoder"]
    assert all(len(memory[name]["wall_s"]) == memory["rounds"] for name in memory["order"])
    machine = result["machine"]
    for key in ("cpu", "python", "numpy", "onnxruntime", "date_utc", "git_commit"):
        assert key in machine
    assert result["model"]["step"]["calls"] == bench.PROFILES["tiny"].model_calls


def test_summary_table_is_printed(tiny_run):
    proc, _result = tiny_run
    assert "replay, whole process: whonetd" in proc.stdout
    assert "live CPU, % of one core: bare loop" in proc.stdout
    assert "RSS start / middle / end" in proc.stdout


def test_missing_model_is_one_line_and_status_2(tmp_path):
    missing = tmp_path / "nope.onnx"
    assert bench.main(["--model", str(missing), "--tiny"]) == 2


@pytest.mark.parametrize(
    ("arch", "names"),
    [("rnn", ()), ("gru", ()), ("lstm", ()), ("idnn", ()), ("rnn", ("speed_sq", "braking_sq"))],
)
def test_numpy_twin_read_back_from_onnx_matches_onnxruntime(tmp_path, arch, names):
    pytest.importorskip("onnx")
    from whonetd.learn.export import onnx_model_bytes, write_sidecar

    rng = np.random.default_rng(3)
    hidden, seq_len, width = 8, 2, FEATURES + len(names)
    gates = {"rnn": 1, "gru": 3, "lstm": 4}
    if arch == "idnn":
        weights = {
            "hidden.weight": rng.normal(0, 0.3, (hidden, seq_len * FEATURES)),
            "hidden.bias": rng.normal(0, 0.3, hidden),
        }
    else:
        g = gates[arch]
        weights = {
            "rnn.weight_ih_l0": rng.normal(0, 0.3, (g * hidden, width)),
            "rnn.weight_hh_l0": rng.normal(0, 0.3, (g * hidden, hidden)),
            "rnn.bias_ih_l0": rng.normal(0, 0.3, g * hidden),
            "rnn.bias_hh_l0": rng.normal(0, 0.3, g * hidden),
        }
    weights["head.weight"] = rng.normal(0, 0.3, (1, hidden))
    weights["head.bias"] = rng.normal(0, 0.3, 1)
    if names:  # the linear part's skip, as whonet-train writes it
        weights["skip.weight"] = rng.normal(0, 0.3, (1, width))
    path = tmp_path / "m.onnx"
    path.write_bytes(onnx_model_bytes(weights, arch, seq_len))
    sidecar = Sidecar(
        seq_len=seq_len,
        radius_m=0.3,
        feature_min=np.zeros(width, np.float32),
        feature_max=np.full(width, 100.0, np.float32),
        architecture=arch,
        hidden_units=hidden,
        features=names,
    )
    write_sidecar(path, sidecar)
    onnx_corrector = load_model(path, wheel_radius_m=0.3)
    twin = modelstep.numpy_twin(path, onnx_corrector.sidecar)
    steps = rng.uniform(0, 100, (seq_len, FEATURES)).astype(np.float32)
    assert twin.correct(steps) == pytest.approx(onnx_corrector.correct(steps), abs=1e-4)


def test_model_step_times_a_model_file_and_its_numpy_twin(tmp_path):
    pytest.importorskip("onnx")
    from whonetd.learn.export import onnx_model_bytes, write_sidecar

    standin, _twin, _note = modelstep.standin_corrector(0.30)
    path = tmp_path / "whonet.onnx"
    rng = np.random.default_rng(5)
    weights = {
        "rnn.weight_ih_l0": rng.normal(0, 0.1, (72, FEATURES)),
        "rnn.weight_hh_l0": rng.normal(0, 0.1, (72, 72)),
        "rnn.bias_ih_l0": rng.normal(0, 0.1, 72),
        "rnn.bias_hh_l0": rng.normal(0, 0.1, 72),
        "head.weight": rng.normal(0, 0.1, (1, 72)),
        "head.bias": rng.normal(0, 0.1, 1),
    }
    path.write_bytes(onnx_model_bytes(weights, "rnn", 2))
    write_sidecar(path, standin.sidecar)
    config, note = resolve_config(None, str(path))
    assert note["corrector"] == "whonet" and config.model == path
    step = modelstep.model_step(straight_drive(4.0), config, build_corrector(config), 30)
    assert step["source"] == "model" and step["calls"] == 30
    assert step["windows_from_drive"] > 0
    assert 0 < step["onnx_us"] <= step["onnx_p99_us"]
    assert 0 < step["numpy_us"] <= step["numpy_p99_us"]
    assert step["numpy_max_abs_diff_m"] < 1e-4


def test_filter_cost_replays_the_very_calls_the_pipeline_made():
    """The recorded calls, replayed into a fresh bank, leave it where the pipeline's own
    bank ended: the cost is measured on the daemon's work, not on a synthetic load."""
    frames = straight_drive(6.0)
    config, _note = resolve_config(None, "none")
    calls, cfg = filtercost.record_calls(frames, config)
    names = {name for name, _, _ in calls}
    assert {"predict", "update_position", "update_course"} <= names
    ours = build_pipeline(config)
    for msg in frames:
        ours.feed(msg)
    fresh = filtercost.FilterBank(cfg)
    for name, args, kwargs in calls:
        getattr(fresh, name)(*args, **kwargs)
    assert np.array_equal(fresh.x, ours.filter.x) and np.array_equal(fresh.P, ours.filter.P)
    cost = filtercost.filter_cost(frames, config, 1)
    assert cost["gnss_fixes"] == sum(name == "update_position" for name in (c[0] for c in calls))
    assert cost["bank_us_per_fix"] > 0 and cost["single_us_per_fix"] > 0


def test_rss_reads_this_process():
    rss, peak = rss_mb()
    assert 0 < rss <= peak


def test_cli_help_lists_the_contract_options():
    proc = subprocess.run(
        [sys.executable, "-m", "whonetd.bench.bench", "--help"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 0
    assert "--json" in proc.stdout and "--quick" in proc.stdout
    assert "--tiny" not in proc.stdout


def test_packaged_config_is_the_default():
    config, note = resolve_config(None, "none")
    assert config.model is None and note["corrector"] == "physics"
    assert Path(config.label).name == "whonetd.toml"
