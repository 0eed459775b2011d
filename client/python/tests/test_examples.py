"""The examples run (the closed loop against the server; the ROS 2 sketch,
which cannot run here, at least compiles)."""

from __future__ import annotations

import py_compile
import re
import subprocess
import sys
from pathlib import Path

from conftest import ServerProcess

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def run_example(server: ServerProcess, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, str(EXAMPLES / "closed_loop_push.py"), "--server", server.address, *args],
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_closed_loop_example_reaches_its_goal(server: ServerProcess) -> None:
    done = run_example(server, "--distance", "1.2")
    assert done.returncode == 0, done.stdout + done.stderr
    assert "reached the goal" in done.stdout
    progress = re.findall(r"^t = +(\d+\.\d) s", done.stdout, re.MULTILINE)
    # One progress line per simulated second.
    assert [float(t) for t in progress] == [float(k) for k in range(1, len(progress) + 1)]
    assert len(progress) >= 3


def test_closed_loop_example_fails_when_out_of_time(server: ServerProcess) -> None:
    done = run_example(server, "--distance", "1.5", "--time-limit", "1")
    assert done.returncode == 1, done.stdout + done.stderr
    assert "did not reach the goal within 1 s" in done.stdout


def test_closed_loop_example_reports_a_refused_config(server: ServerProcess) -> None:
    done = run_example(server, "--horizon", "1")
    assert done.returncode == 2
    assert "config.mpc.horizon" in done.stderr


def test_ros2_sketch_compiles_and_says_it_is_untested(tmp_path: Path) -> None:
    source = EXAMPLES / "ros2_node_sketch.py"
    py_compile.compile(str(source), cfile=str(tmp_path / "sketch.pyc"), doraise=True)
    head = source.read_text().split('"""')[1]
    assert "UNTESTED" in head and "never been run" in head
