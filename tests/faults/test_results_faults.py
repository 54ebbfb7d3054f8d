"""The fault matrix, the results folder: read-only, full at the start, full mid-run.

The tests run as root, for whom permission bits do not stop writes: the folder is a tmpfs mounted
(read-only, or small) in a mount namespace of the ``pieso-hil run`` subprocess alone
(``unshare -m``); before the namespace ends, what the run left there is copied out for the test.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import yaml

from tests.conftest import REPO, demo_config, run_cli
from tests.emulator_helpers import unique_channel
from tests.faults.conftest import assert_motor_safe

pytestmark = pytest.mark.skipif(
    shutil.which("unshare") is None, reason="needs unshare(1) for a mount namespace"
)

MAX_COMMAND = 2.0  # V, safety.max_command of configs/pme1r_demo.yaml

# $1 the results folder, $2 where to copy what it holds at the end, $3 tmpfs options, $4 "fill" to
# fill it before the run; the rest is the command. The namespace, and the tmpfs, end with sh.
_SCRIPT = r"""
out=$1 copy=$2 options=$3 fill=$4; shift 4
mount -t tmpfs -o "$options" tmpfs "$out" || exit 99
if [ "$fill" = fill ]; then cat /dev/zero > "$out/filler" 2>/dev/null; fi
"$@"; rc=$?
cp -a "$out/." "$copy/"
exit $rc
"""


def _run_on_tmpfs(
    tmp_path: Path, config: Path, options: str, fill: bool = False, duration: float = 6
) -> tuple[subprocess.CompletedProcess[str], Path]:
    """``pieso-hil run CONFIG --out OUT`` with OUT a tmpfs of ``options``; the output and a copy of OUT."""
    out, copy = tmp_path / "runs", tmp_path / "copy"
    out.mkdir()
    copy.mkdir()
    command = [
        sys.executable,
        "-m",
        "pieso_hil",
        "run",
        str(config),
        "--duration",
        str(duration),
        "--out",
        str(out),
    ]
    done = subprocess.run(
        [
            "unshare",
            "-m",
            "sh",
            "-c",
            _SCRIPT,
            "sh",
            str(out),
            str(copy),
            options,
            "fill" if fill else "",
            *command,
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert done.returncode != 99, done.stderr
    return done, copy


def _no_bus_config(tmp_path: Path) -> Path:
    """The demo config on a SocketCAN channel that does not exist: opening the bus would fail loudly."""
    path = demo_config(tmp_path, unique_channel("res"))
    document = yaml.safe_load(path.read_text())
    del document["emulator"]
    document["bus"] = {"interface": "socketcan", "channel": "can-that-does-not-exist"}
    path.write_text(yaml.safe_dump(document))
    return path


@pytest.mark.timeout(60)
@pytest.mark.parametrize(
    ("options", "fill", "reason"),
    [
        ("ro,size=64k", False, "Read-only file system"),
        ("size=64k", True, "No space left on device"),
    ],
)
def test_an_unwritable_results_folder_is_one_line_and_exit_4_before_any_bus_opens(
    tmp_path: Path, options: str, fill: bool, reason: str
) -> None:
    """Rows "results folder read-only or full" where it can be known at start: the run folder's
    write probe fails, before the bus opens (the config's bus does not exist: opening it would
    be a different error)."""
    done, copy = _run_on_tmpfs(tmp_path, _no_bus_config(tmp_path), options, fill)
    assert done.returncode == 4, done.stderr
    assert (
        done.stderr.strip()
        == f"pieso-hil: --out {tmp_path / 'runs'}: cannot create a run folder ({reason})"
    )
    assert done.stdout == ""
    assert not [
        p for p in copy.iterdir() if p.is_dir() and any(p.iterdir())
    ]  # no run folder with anything in it


def _split_unsaved(stdout: str) -> dict[str, Any]:
    """The documents the CLI prints when it could not write them: ``# NAME`` then the text."""
    _, _, rest = stdout.partition("# identified.yaml\n")
    identified, _, run = rest.partition("# run.json\n")
    return {"identified.yaml": yaml.safe_load(identified), "run.json": json.loads(run)}


@pytest.mark.timeout(90)
def test_a_results_folder_that_fills_mid_run(tmp_path: Path) -> None:
    """Row "results folder full" mid-run: a 96 kB tmpfs takes the start and the first periodic
    results, then can.log and trajectory.csv fill it. The loop runs to its end, the drive is left
    safe, the failure is reported, the results are printed in full (exit 4), and every result
    file on disk is a complete, earlier one."""
    config = demo_config(
        tmp_path, unique_channel("full"), results={"periodic_s": 0.5}, sinks={"status_line": "off"}
    )
    done, copy = _run_on_tmpfs(tmp_path, config, "size=96k")
    assert done.returncode == 4, done.stdout + done.stderr
    assert "Traceback" not in done.stderr
    assert "pme1r-demo: completed after 600 ticks" in done.stdout
    warnings = [
        line for line in done.stderr.splitlines() if line.startswith("pieso-hil: warning: ")
    ]
    assert any(
        "results not written to" in line and "No space left on device" in line for line in warnings
    ), done.stderr
    assert any("can.log is incomplete" in line for line in warnings) or any(
        "trajectory.csv is incomplete" in line for line in warnings
    ), done.stderr
    unsaved = _split_unsaved(done.stdout)
    run = unsaved["run.json"]
    assert run["reason"] == "completed" and run["loop"]["ticks"] == 600
    assert_motor_safe(run["emulator"], MAX_COMMAND)
    identified = unsaved["identified.yaml"]
    assert set(identified["parameters"]) == {"b", "d", "q"} and "validation" in identified
    # on disk: whatever is there is whole (atomic writes: the last complete periodic results)
    (run_dir,) = [p for p in copy.iterdir() if p.is_dir()]
    assert not list(run_dir.glob(".*.tmp"))
    on_disk = json.loads((run_dir / "run.json").read_text())
    assert on_disk["reason"] == "running" and 0 < on_disk["loop"]["ticks"] < 600
    assert set(yaml.safe_load((run_dir / "identified.yaml").read_text())["parameters"]) == {
        "b",
        "d",
        "q",
    }
    yaml.safe_load((run_dir / "config.yaml").read_text())
    # the cut-short CAN log still replays: its torn last line is skipped and counted
    replay = run_cli(
        "replay",
        str(run_dir / "can.log"),
        "--config",
        str(run_dir / "config.yaml"),
        "--out",
        str(tmp_path / "replay"),
        timeout=60,
    )
    assert replay.returncode == 0, replay.stderr
    print(
        f"full mid-run: exit {done.returncode}; on disk run.json at tick {on_disk['loop']['ticks']}, can.log {(run_dir / 'can.log').stat().st_size} B, "
        f"trajectory.csv {(run_dir / 'trajectory.csv').stat().st_size} B; warnings: {warnings}; replay: {replay.stdout.strip().splitlines()[-2:]}"
    )
