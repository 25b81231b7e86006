"""whonet-eval end to end on tiny simulated drives: report.json per the contract, md, figures."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from helpers import PACKAGED_CONFIG

from whonetd.evaluation.evaluate import main
from whonetd.evaluation.reference import EvalLog, Manifests, read_truth
from whonetd.evaluation.scoring import whonet_corrections
from whonetd.sim import simulate, write_drive

ROW_KEYS = {
    "group",
    "outage_s",
    "method",
    "sequences",
    "distance_m",
    "crse",
    "cte",
    "end_error_2d_m",
}
STATS_KEYS = {"max", "min", "mean", "std"}


@pytest.fixture(scope="module")
def corpus(tmp_path_factory) -> Path:
    """A 200 s town drive and a 30 s hard brake in DIR/test, described by DIR/manifest.json."""
    root = tmp_path_factory.mktemp("corpus")
    (root / "test").mkdir()
    files = []
    for name, scenario, seconds, seed in (
        ("0000_town", "town", 200.0, 3),
        ("0001_hard_brake", "hard_brake", 30.0, 4),
    ):
        write_drive(simulate(scenario, seconds, seed), root / "test" / f"{name}.asc")
        files.append(
            {
                "log": f"test/{name}.asc",
                "truth": f"test/{name}.csv",
                "split": "test",
                "scenario": scenario,
            }
        )
    (root / "manifest.json").write_text(json.dumps({"files": files}))
    return root


@pytest.fixture(scope="module")
def tiny_model(corpus, tmp_path_factory) -> Path:
    """A tiny WhONet trained in seconds with whonet-train on the hard-brake drive."""
    pytest.importorskip("torch")
    pytest.importorskip("onnx")
    from whonetd.learn.train import main as train_main

    out = tmp_path_factory.mktemp("model") / "tiny.onnx"
    argv = [
        "--config",
        str(PACKAGED_CONFIG),
        "-o",
        str(out),
        "--hidden",
        "8",
        "--epochs",
        "3",
        "--val-fraction",
        "0",
        "--force",  # three epochs need not beat physics; the evaluator is tested, not the model
        "--no-progress",
        str(corpus / "test" / "0001_hard_brake.asc"),
    ]
    assert train_main(argv) == 0
    return out


def run_eval(out: Path, model: str, *logs: Path) -> dict:
    argv = [
        "--config",
        str(PACKAGED_CONFIG),
        "--model",
        model,
        "--out",
        str(out),
        "--no-progress",
        *map(str, logs),
    ]
    assert main(argv) == 0
    return json.loads((out / "report.json").read_text())


def check_rows(rows: list[dict], methods: set[str]) -> None:
    """Every row exactly as contract section 7 says."""
    for row in rows:
        assert set(row) == ROW_KEYS
        assert isinstance(row["group"], str)
        assert isinstance(row["outage_s"], int) and isinstance(row["sequences"], int)
        assert row["method"] in methods and row["sequences"] >= 1
        for key in ("distance_m", "crse", "cte", "end_error_2d_m"):
            s = row[key]
            assert set(s) == STATS_KEYS
            assert all(isinstance(v, float) for v in s.values())
            assert s["min"] <= s["mean"] <= s["max"] and s["std"] >= 0
        if row["sequences"] == 1:
            assert row["crse"]["std"] == 0 and row["crse"]["min"] == row["crse"]["max"]


def test_physics_only_report(corpus, tmp_path):
    town = corpus / "test" / "0000_town.asc"
    brake = corpus / "test" / "0001_hard_brake.asc"
    # the same town drive without truth nor manifest: GNSS reference, group from the file name
    alone = tmp_path / "logs" / "drive_gnss.asc"
    alone.parent.mkdir()
    shutil.copy(town, alone)
    doc = run_eval(tmp_path / "out", "none", town, brake, alone)
    rows = doc["results"]
    check_rows(rows, {"physics", "calibrated"})
    keys = [(r["group"], r["outage_s"], r["method"]) for r in rows]
    assert len(keys) == len(set(keys))
    seqs = {(g, o): r["sequences"] for (g, o, _), r in zip(keys, rows, strict=True)}
    # 199 whole seconds of town: 6 x 30, 3 x 60, 1 x 120, 1 x 180; 29 s of hard brake: 2 x 10
    assert seqs[("town", 30)] == 6 and seqs[("town", 60)] == 3
    assert seqs[("town", 120)] == 1 and seqs[("town", 180)] == 1
    assert seqs[("hard_brake", 10)] == 2
    assert {m for g, o, m in keys if g == "hard_brake"} == {"physics", "calibrated"}
    # GNSS reference: seconds before the heading is known have no reference, so fewer sequences
    assert 1 <= seqs[("drive_gnss", 30)] <= 6
    logs = {Path(entry["log"]).name: entry for entry in doc["meta"]["logs"]}
    assert logs["0000_town.asc"]["reference"] == "truth"
    assert logs["drive_gnss.asc"]["reference"] == "gnss"
    gnss30 = logs["drive_gnss.asc"]["sequences"]["30"]
    assert gnss30["evaluated"] == seqs[("drive_gnss", 30)]
    assert gnss30["evaluated"] + gnss30["skipped"] == 6
    # truth reference: the 180 s sequence's distance is the truth's path length over 0-180 s
    truth = read_truth(town.with_suffix(".csv"))
    at = np.interp(np.arange(181.0), truth["t"], truth["distance_m"])
    row = next(r for r in rows if r["group"] == "town" and r["outage_s"] == 180)
    assert row["distance_m"]["max"] == pytest.approx(np.sum(np.abs(np.diff(at))), rel=1e-9)
    # the GNSS-referenced copy: the same drive, so about the same distances and errors
    g = next(r for r in rows if r["group"] == "drive_gnss" and r["outage_s"] == 60)
    t = next(r for r in rows if r["group"] == "town" and r["outage_s"] == 60)
    assert g["distance_m"]["max"] <= 1.05 * t["distance_m"]["max"]
    assert g["distance_m"]["min"] >= 0.95 * t["distance_m"]["min"]
    assert g["crse"]["mean"] < 3 * t["crse"]["mean"] + 3.0
    md = (tmp_path / "out" / "report.md").read_text()
    assert "## town: 180 s outages" in md and "## hard_brake: 10 s outages" in md
    assert "| Max |" in md and "| σ |" in md and "WhONet" not in md.split("## 2-D")[0]
    for name in (
        "growth_town_180s.png",
        "growth_hard_brake_10s.png",
        "trajectory_town.png",
        "mean_crse_cte_180s.png",
        "max_crse_cte_10s.png",
    ):
        assert (tmp_path / "out" / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert name in doc["meta"]["figures"]


def test_with_a_tiny_model(corpus, tiny_model, tmp_path):
    town = corpus / "test" / "0000_town.asc"
    brake = corpus / "test" / "0001_hard_brake.asc"
    doc = run_eval(tmp_path / "out", str(tiny_model), town, brake)
    rows = doc["results"]
    methods = {"physics", "calibrated", "whonet", "whonet_calibrated"}
    check_rows(rows, methods)
    table = {(r["group"], r["outage_s"], r["method"]): r for r in rows}
    assert {m for g, o, m in table if (g, o) == ("town", 180)} == methods
    sidecar = json.loads(tiny_model.with_suffix(".json").read_text())
    assert sidecar["target"] == doc["meta"]["model_target"] == "calibrated"
    assert doc["meta"]["physics_radius_m"] == sidecar["radius_m"]
    # the correction changes the displacement, so the errors differ from physics
    assert table[("town", 30, "whonet")]["crse"] != table[("town", 30, "physics")]["crse"]
    # the distance travelled is the reference's: the same for every method
    assert (
        table[("town", 30, "whonet")]["distance_m"] == table[("town", 30, "physics")]["distance_m"]
    )
    assert "extra_results" not in doc
    assert "town" in doc["acceptance"]["mean_crse_180s_ratio"]
    assert "hard_brake" in doc["acceptance"]["challenging_max_crse"]
    learned = doc["acceptance"]["whonet_calibrated_vs_calibrated"]
    assert set(learned) == {"town", "hard_brake"}
    town, cal = table[("town", 180, "whonet_calibrated")], table[("town", 180, "calibrated")]
    assert learned["town"]["ratio"] == pytest.approx(town["crse"]["mean"] / cal["crse"]["mean"])
    brake = table[("hard_brake", 10, "whonet_calibrated")]["crse"]["max"]
    cal_brake = table[("hard_brake", 10, "calibrated")]["crse"]["max"]
    assert learned["hard_brake"]["ratio"] == pytest.approx(brake / cal_brake)
    md = (tmp_path / "out" / "report.md").read_text()
    assert "CRSE WhONet" in md and "error reduction against the physics model" in md
    assert "WhONet on the calibrated odometry over the calibration alone" in md
    assert "issue" not in md and "target <=" not in md
    assert (tmp_path / "out" / "trajectory_hard_brake.png").is_file()


def test_a_group_without_sequences_has_no_row(corpus, tmp_path):
    # 29 whole seconds under a long-outage group name: no 30 s sequence, hence no row
    log = tmp_path / "short.asc"
    shutil.copy(corpus / "test" / "0001_hard_brake.asc", log)
    shutil.copy(corpus / "test" / "0001_hard_brake.csv", log.with_suffix(".csv"))
    doc = run_eval(tmp_path / "out", "none", log)
    assert doc["results"] == []
    assert doc["meta"]["logs"][0]["group"] == "short"
    assert (tmp_path / "out" / "report.md").is_file()


def test_groups_from_the_manifest_in_the_folder_or_above(corpus, tmp_path):
    m = Manifests()
    assert m.group(corpus / "test" / "0000_town.asc") == "town"
    assert m.group(corpus / "test" / "0001_hard_brake.asc") == "hard_brake"
    (tmp_path / "x").mkdir()
    assert m.group(tmp_path / "x" / "my_drive.asc") == "my_drive"


@pytest.mark.parametrize("what", ["log", "config", "model"])
def test_missing_input_is_one_line_and_exit_2(corpus, tmp_path, capsys, what):
    log = corpus / "test" / "0001_hard_brake.asc"
    suffix = {"log": ".asc", "config": ".toml", "model": ".onnx"}[what]
    missing = tmp_path / f"missing{suffix}"
    argv = {
        "log": ["--config", str(PACKAGED_CONFIG), "--model", "none", str(missing)],
        "config": ["--config", str(missing), "--model", "none", str(log)],
        "model": ["--config", str(PACKAGED_CONFIG), "--model", str(missing), str(log)],
    }[what]
    assert main([*argv, "--out", str(tmp_path / "out"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(missing) in err[0] and err[0].startswith("whonet-eval: ")
    assert not (tmp_path / "out" / "report.json").exists()


class OnesModel:
    """A stand-in corrector: +1 m for every window it is given."""

    seq_len = 3

    def correct_batch(self, x: np.ndarray) -> np.ndarray:
        assert x.shape[1:] == (3, 40)
        return np.ones(len(x), np.float32)


def test_whonet_correction_needs_seq_len_valid_seconds_of_history():
    n = 10
    log = EvalLog(
        path=Path("x.asc"),
        group="town",
        reference="truth",
        first_s=1,
        features=np.ones((n, 40), np.float32),
        rear_rad=np.ones(n),
        dpsi_rad=np.zeros(n),
        present=np.ones(n, bool),
        valid=np.ones(n, bool),
        ref_m=np.ones(n),
        ref_lat=np.zeros(n + 1),
        ref_lon=np.zeros(n + 1),
        ref_heading_deg=np.zeros(n + 1),
    )
    log.present[5] = False  # a gap
    out = whonet_corrections(log, OnesModel())
    np.testing.assert_array_equal(out, [0, 0, 1, 1, 1, 0, 0, 0, 1, 1])


def straight_log(group: str, rear: np.ndarray, ref: np.ndarray, step_m: float) -> EvalLog:
    """A log of ``len(rear)`` seconds heading north, ``step_m`` a second, every second usable."""
    n = len(rear)
    return EvalLog(
        path=Path("x.asc"),
        group=group,
        reference="truth",
        first_s=1,
        features=np.zeros((n, 40), np.float32),
        rear_rad=rear,
        dpsi_rad=np.zeros(n),
        present=np.ones(n, bool),
        valid=np.ones(n, bool),
        ref_m=ref,
        ref_lat=52.4 + np.arange(n + 1) * step_m / 111_000.0,
        ref_lon=np.full(n + 1, -1.5),
        ref_heading_deg=np.zeros(n + 1),
    )


@pytest.mark.parametrize("target", ["calibrated", "physics"])
def test_whonet_calibrated_is_the_correction_on_the_calibrated_odometry(target):

    from whonetd.evaluation.scoring import evaluate_log

    n = 700
    rear = np.full(n, 30.0)  # rad a second: 9 m at the nominal 0.30 m
    residual = np.where(np.arange(n) % 7 < 3, 0.05, -0.02)  # what only the model knows
    scale = 1.01  # the tyre, which calibration finds
    if target == "calibrated":
        ref = scale * 0.30 * rear + residual
    else:
        ref = scale * (0.30 * rear + residual)
    log = straight_log("town", rear, ref, 9.09)
    results, _ = evaluate_log(log, 0.30, residual, target=target)
    late = [r for r in results if r.start_s >= 300]
    assert late and all(abs(r.crse["whonet_calibrated"]) < 1e-6 for r in late)
    assert all(r.crse["calibrated"] > 0.01 * r.outage_s for r in late)


def test_the_learned_ratio_without_the_sequences_that_have_no_calibration_window():

    from whonetd.evaluation.scoring import acceptance, aggregate, evaluate_log

    n = 60  # six 10 s sequences; the first has nothing before it to calibrate on
    rear = np.full(n, 30.0)
    residual = np.where(np.arange(n) % 3 == 0, 0.04, -0.02)  # zero mean: not a scale
    ref = 1.02 * 0.30 * rear + residual  # tyres 2 % large, uncalibrated in the first 10 s
    log = straight_log("hard_brake", rear, ref, 9.2)
    results, _ = evaluate_log(log, 0.30, 0.5 * residual, target="calibrated")
    assert [r.calibrated for r in results] == [False] + [True] * 5
    methods = ["physics", "calibrated", "whonet", "whonet_calibrated"]
    windowed = aggregate([r for r in results if r.calibrated], methods[1::2])
    learned = acceptance(aggregate(results, methods), windowed)["whonet_calibrated_vs_calibrated"]
    row = learned["hard_brake"]
    # over every sequence the uncalibrated first one (2 % of 90 m) sets both maxima
    assert row["ratio"] == pytest.approx(1.0, abs=0.05) and not row["pass"]
    later = row["after_calibration"]
    assert later["sequences"] == 5
    # with a window, calibration leaves the residual and the model removes half of it
    assert later["ratio"] == pytest.approx(0.5, abs=0.05)
    assert later["calibrated_crse"] == pytest.approx(np.sum(np.abs(residual[10:20])), rel=0.1)
