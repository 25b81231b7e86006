"""The lean install: the daemon needs no plotting nor training; the tools say what is missing."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import tomllib

from helpers import REPO

from whonetd.evaluation.evaluate import main as eval_main
from whonetd.evaluation.figures import FIGURES_SKIPPED
from whonetd.learn.train import main as train_main
from whonetd.sim import simulate, write_drive

#: Packages of the extras that the daemon must never import.
NOT_FOR_THE_DAEMON = ("matplotlib", "torch", "onnx")


def test_core_dependencies_leave_plotting_and_training_to_extras():
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    core = {re.split(r"[<>=\[ ]", d)[0] for d in project["dependencies"]}
    extras = project["optional-dependencies"]
    assert core.isdisjoint(NOT_FOR_THE_DAEMON)
    assert any(d.startswith("matplotlib") for d in extras["plots"])
    assert {d.split("=")[0].split(">")[0] for d in extras["train"]} >= {"torch", "onnx"}


def test_a_replay_imports_neither_plotting_nor_training(tmp_path):
    code = (
        "import sys\n"
        "from whonetd.run.cli import main\n"
        f"rc = main(['--replay', {str(REPO / 'examples' / 'drive.asc')!r}, '--fast',"
        f" '--output-jsonl', {str(tmp_path / 'fixes.jsonl')!r}])\n"
        f"print(rc, sorted(m for m in {NOT_FOR_THE_DAEMON!r} if m in sys.modules))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True
    )
    assert out.stdout.strip() == "0 []"
    assert (tmp_path / "fixes.jsonl").stat().st_size > 0


def test_whonet_eval_without_matplotlib_writes_the_report_and_says_so(
    tmp_path, monkeypatch, capsys
):
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib -> ImportError
    log = tmp_path / "town.asc"
    write_drive(simulate("town", 40.0, 3), log)
    out = tmp_path / "out"
    assert eval_main(["--model", "none", "--out", str(out), "--no-progress", str(log)]) == 0
    err = capsys.readouterr().err
    assert err.count(FIGURES_SKIPPED) == 1
    doc = json.loads((out / "report.json").read_text())
    assert doc["meta"]["figures"] == [] and doc["meta"]["figures_skipped"] == FIGURES_SKIPPED
    assert (out / "report.md").stat().st_size > 0
    assert not list(out.glob("*.png"))


def test_whonet_train_without_torch_names_the_extra_in_one_line(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "torch", None)
    log = tmp_path / "a.asc"
    write_drive(simulate("town", 20.0, 3), log)
    assert train_main(["-o", str(tmp_path / "m.onnx"), "--no-progress", str(log)]) == 2
    err = capsys.readouterr().err
    assert err == (
        "whonet-train: training needs the train extra (torch is not installed): "
        "pip install 'whonetd[train]'\n"
    )
    assert not (tmp_path / "m.onnx").exists()
