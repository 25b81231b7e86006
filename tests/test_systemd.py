"""The systemd files: the settings the daemon relies on, checked by systemd's own tools."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

SYSTEMD = Path(__file__).parents[1] / "systemd"


def unit_settings(path: Path) -> dict[str, list[str]]:
    """``Section.Key`` -> every value assigned to it, in order (systemd keys may repeat)."""
    settings: dict[str, list[str]] = {}
    section = ""
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("["):
            section = line.strip("[]")
            continue
        key, _, value = line.partition("=")
        settings.setdefault(f"{section}.{key.strip()}", []).append(value.strip())
    return settings


def test_service_settings() -> None:
    unit = unit_settings(SYSTEMD / "whonetd.service")
    expected = {
        "Service.Type": "notify",
        "Service.NotifyAccess": "main",
        "Service.WatchdogSec": "10",
        "Service.Restart": "on-failure",
        "Service.RestartPreventExitStatus": "2",
        "Service.LimitNOFILE": "4096",
        "Service.User": "whonetd",
        "Service.Group": "whonetd",
        "Service.RuntimeDirectory": "whonetd",
        "Service.RuntimeDirectoryMode": "0750",
        "Service.StateDirectory": "whonetd",
        "Service.ConfigurationDirectory": "whonetd",
        "Service.ProtectSystem": "strict",
        "Service.ProtectHome": "yes",
        "Service.NoNewPrivileges": "yes",
        "Service.PrivateTmp": "yes",
        "Service.CapabilityBoundingSet": "",
        "Service.AmbientCapabilities": "",
        "Service.RestrictAddressFamilies": "AF_UNIX AF_CAN AF_INET AF_INET6 AF_NETLINK",
        "Service.MemoryDenyWriteExecute": "yes",
        "Service.SystemCallArchitectures": "native",
        "Install.WantedBy": "multi-user.target",
    }
    assert {key: unit.get(key, ["<absent>"])[-1] for key in expected} == expected
    (exec_start,) = unit["Service.ExecStart"]
    # The installed config names the socket (contract section 1), not the command line.
    assert exec_start.split()[1:] == ["--config", "/etc/whonetd/whonetd.toml"]


def test_networkd_files() -> None:
    can0 = unit_settings(SYSTEMD / "network" / "80-can0.network")
    assert can0["Match.Name"] == ["can0"]
    assert can0["CAN.BitRate"] == ["500K"]
    assert can0["CAN.RestartSec"] == ["100ms"]
    vcan = unit_settings(SYSTEMD / "network" / "80-vcan0.netdev")
    assert (vcan["NetDev.Name"], vcan["NetDev.Kind"]) == (["vcan0"], ["vcan"])
    assert unit_settings(SYSTEMD / "network" / "80-vcan0.network")["Match.Name"] == ["vcan0"]


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
@pytest.mark.parametrize("name", ["whonetd.service", "can-up@.service"])
def test_systemd_analyze_verify(tmp_path: Path, name: str) -> None:
    # verify also checks that ExecStart's program exists: point it at one that does.
    text = (SYSTEMD / name).read_text().replace("/usr/local/bin/whonetd", "/bin/true")
    unit = tmp_path / name.replace("@.", "@can0.")
    unit.write_text(text)
    done = subprocess.run(
        ["systemd-analyze", "verify", "--man=no", str(unit)], capture_output=True, timeout=60
    )
    assert done.returncode == 0, done.stderr.decode()
    assert done.stderr.decode().strip() == ""


@pytest.mark.skipif(shutil.which("systemd-sysusers") is None, reason="systemd-sysusers missing")
def test_sysusers_creates_user_and_group(tmp_path: Path) -> None:
    etc = tmp_path / "etc"
    etc.mkdir()
    for name in ("passwd", "group", "shadow", "gshadow"):
        (etc / name).write_text("root:x:0:0:root:/root:/bin/sh\n" if name == "passwd" else "")
    done = subprocess.run(
        ["systemd-sysusers", f"--root={tmp_path}", str(SYSTEMD / "sysusers.d" / "whonetd.conf")],
        capture_output=True,
        timeout=60,
    )
    assert done.returncode == 0, done.stderr.decode()
    (user,) = [line for line in (etc / "passwd").read_text().splitlines() if "whonetd" in line]
    assert user.startswith("whonetd:x:")
    assert user.split(":")[5] == "/var/lib/whonetd"
    assert any(line.startswith("whonetd:") for line in (etc / "group").read_text().splitlines())


MDWE_PROBE = """
import ctypes, mmap, sys
if ctypes.CDLL(None, use_errno=True).prctl(65, 1, 0, 0, 0) != 0:  # PR_SET_MDWE, REFUSE_EXEC_GAIN
    sys.exit(77)
try:
    mmap.mmap(-1, 4096, prot=mmap.PROT_READ | mmap.PROT_WRITE | mmap.PROT_EXEC)
    sys.exit("W+X memory still allowed")
except OSError:
    pass
import numpy as np
import onnxruntime as ort
from onnx import TensorProto, helper
h = 8
w = helper.make_tensor("W", TensorProto.FLOAT, [1, 3 * h, 40], [0.01] * (3 * h * 40))
r = helper.make_tensor("R", TensorProto.FLOAT, [1, 3 * h, h], [0.01] * (3 * h * h))
graph = helper.make_graph(
    [helper.make_node("GRU", ["x", "W", "R"], ["", "y"], hidden_size=h)], "g",
    [helper.make_tensor_value_info("x", TensorProto.FLOAT, [5, None, 40])],
    [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, None, h])], [w, r])
model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 14)])
model.ir_version = 8
session = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
print(session.run(None, {"x": np.ones((5, 2, 40), np.float32)})[0].shape)
import can, pyproj, whonetd.shell.server
"""


def test_runtime_needs_no_writable_executable_memory() -> None:
    # MemoryDenyWriteExecute=yes in the unit: the kernel's PR_SET_MDWE enforces the same rule.
    pytest.importorskip("onnx")
    done = subprocess.run([sys.executable, "-c", MDWE_PROBE], capture_output=True, timeout=120)
    if done.returncode == 77:
        pytest.skip("kernel without PR_SET_MDWE (Linux < 6.3)")
    assert done.returncode == 0, done.stderr.decode()
    assert done.stdout.decode().strip() == "(1, 2, 8)"
