"""Fixtures: the real ``freepush-server`` binary, started on loopback.

The binary is ``$FREEPUSH_SERVER_BIN``, else ``<repo>/target/release/freepush-server``
(build it with ``cargo build --release -p freepush-server``).
"""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

import freepush

REPO_ROOT = Path(__file__).resolve().parents[3]
LISTENING = re.compile(r"freepush-server listening on (\S+)")


def server_binary() -> Path:
    path = Path(os.environ.get("FREEPUSH_SERVER_BIN", REPO_ROOT / "target/release/freepush-server"))
    if not path.is_file():
        pytest.fail(
            f"freepush-server binary not found at {path}: build it with "
            "`cargo build --release -p freepush-server` or set FREEPUSH_SERVER_BIN",
            pytrace=False,
        )
    return path


def free_port() -> int:
    """A loopback port nothing listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class ServerProcess:
    """One ``freepush-server serve`` process (in its own process group, so
    its solver workers go with it)."""

    def __init__(
        self,
        binary: Path,
        log_dir: Path,
        listen: str = "127.0.0.1:0",
        workers: int = 1,
        extra_args: tuple[str, ...] = (),
        extra: tuple[str, ...] = (),
    ):
        self.binary = binary
        self.extra = extra
        self.listen = listen
        self.workers = workers
        self.extra_args = extra_args
        self.log_dir = log_dir
        self.process: subprocess.Popen[str] | None = None
        self.address = ""
        self.starts = 0

    def start(self, timeout: float = 30.0) -> str:
        """Starts the server and returns the address it printed once bound."""
        assert self.process is None, "already running"
        self.starts += 1
        log = self.log_dir / f"freepush-server-{self.starts}.log"
        env = {k: v for k, v in os.environ.items() if not k.startswith("FREEPUSH_")}
        env.setdefault("RUST_BACKTRACE", "1")
        with open(log, "w", encoding="utf-8") as stderr:
            self.process = subprocess.Popen(
                [
                    str(self.binary),
                    "serve",
                    "--listen",
                    self.listen,
                    "--workers",
                    str(self.workers),
                    *self.extra_args,
                    *self.extra,
                ],
                stdout=subprocess.PIPE,
                stderr=stderr,
                stdin=subprocess.DEVNULL,
                text=True,
                env=env,
                start_new_session=True,
            )
        found: list[str] = []

        def read() -> None:
            assert self.process is not None and self.process.stdout is not None
            for line in self.process.stdout:
                m = LISTENING.search(line)
                if m:
                    found.append(m.group(1))
                    return

        reader = threading.Thread(target=read, daemon=True)
        reader.start()
        reader.join(timeout)
        if not found:
            self.kill()
            raise RuntimeError(
                f"freepush-server did not report its address within {timeout:g} s; "
                f"stderr:\n{log.read_text()[-4000:]}"
            )
        self.address = found[0]
        return self.address

    def kill(self, sig: int = signal.SIGKILL) -> None:
        """Ends the server's process group with ``sig`` and waits for it."""
        if self.process is None:
            return
        try:
            os.killpg(self.process.pid, sig)
        except ProcessLookupError:
            pass
        try:
            self.process.wait(timeout=15)
        except subprocess.TimeoutExpired:
            os.killpg(self.process.pid, signal.SIGKILL)
            self.process.wait(timeout=5)
        if self.process.stdout is not None:
            self.process.stdout.close()
        self.process = None

    def stop(self) -> None:
        """A graceful stop (SIGTERM, the server drains), then the group."""
        if self.process is None:
            return
        try:
            self.process.send_signal(signal.SIGTERM)
            self.process.wait(timeout=15)
        except subprocess.TimeoutExpired:
            pass
        self.kill()


@pytest.fixture(scope="session")
def server_bin() -> Path:
    return server_binary()


@pytest.fixture(scope="session")
def server(server_bin: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerProcess]:
    """One server for the whole run, on a free loopback port, one worker."""
    proc = ServerProcess(server_bin, tmp_path_factory.mktemp("server"))
    proc.start()
    yield proc
    proc.stop()


@pytest.fixture()
def client(server: ServerProcess) -> Iterator[freepush.Client]:
    with freepush.connect(server.address, timeout=10.0) as c:
        yield c


@pytest.fixture()
def restartable_server(server_bin: Path, tmp_path: Path) -> Iterator[ServerProcess]:
    """A server of its own on a fixed free port, for restart tests."""
    proc = ServerProcess(server_bin, tmp_path, listen=f"127.0.0.1:{free_port()}")
    yield proc
    proc.kill()


def wait_until(predicate: Callable[[], bool], timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")
        time.sleep(0.05)
