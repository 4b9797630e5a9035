"""Shared pytest fixtures. Each block says who owns it; add yours as a separate block."""

from __future__ import annotations

import getpass
import os
import shutil
import socket
import subprocess
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from hypothesis import settings

# --- mosquitto broker (telemetry tests) ------------------------------------------------------

MOSQUITTO = shutil.which("mosquitto") or "/usr/sbin/mosquitto"
MOSQUITTO_PASSWD = shutil.which("mosquitto_passwd") or "/usr/bin/mosquitto_passwd"


def _free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class MosquittoBroker:
    """A real mosquitto on a free loopback port; ``stop()``/``start()`` keep the port."""

    directory: Path
    host: str = "127.0.0.1"
    port: int = field(default_factory=_free_tcp_port)
    process: subprocess.Popen[bytes] | None = None
    passwords: dict[str, str] = field(default_factory=dict)  # non-empty: no anonymous clients

    def start(self) -> None:
        conf = self.directory / "mosquitto.conf"
        # as root, mosquitto would switch to the 'mosquitto' user, which cannot read tmp_path
        lines = [f"listener {self.port} {self.host}", "persistence false",
                 f"user {getpass.getuser()}"]
        if self.passwords:
            pw = self.directory / "passwords"
            pw.write_text("")
            for user, password in self.passwords.items():
                subprocess.run([MOSQUITTO_PASSWD, "-b", str(pw), user, password],
                               check=True, capture_output=True, timeout=30)
            lines += ["allow_anonymous false", f"password_file {pw}"]
        else:
            lines.append("allow_anonymous true")
        conf.write_text("\n".join(lines) + "\n")
        log = (self.directory / "mosquitto.log").open("ab")
        self.process = subprocess.Popen([MOSQUITTO, "-c", str(conf)], stdout=log,
                                        stderr=subprocess.STDOUT)
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise RuntimeError(f"mosquitto exited: {(self.directory / 'mosquitto.log').read_text()}")
            try:
                with socket.create_connection((self.host, self.port), timeout=0.2):
                    return
            except OSError:
                time.sleep(0.02)
        raise RuntimeError(f"mosquitto did not listen on {self.port}")

    def stop(self) -> None:
        if self.process is not None and self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(timeout=5)
        self.process = None


@pytest.fixture
def mosquitto(tmp_path: Path) -> Iterator[MosquittoBroker]:
    if not Path(MOSQUITTO).exists():
        pytest.fail("mosquitto is not installed (apt-get install mosquitto); MQTT tests need it")
    broker = MosquittoBroker(tmp_path)
    broker.start()
    try:
        yield broker
    finally:
        broker.stop()


# --- hypothesis profiles (flocking property tests; issue 8, determinism) ---------------------
# "ci": the same examples on every run (derandomize=True, which also means no example
# database), so a CI failure reproduces anywhere with HYPOTHESIS_PROFILE=ci. "dev": fresh
# random examples each run, failures replayed from .hypothesis/. Both print the
# @reproduce_failure blob. CI (set in CI runs) selects "ci", HYPOTHESIS_PROFILE or
# --hypothesis-profile override. Example counts are unchanged, so `make test` is no slower.

settings.register_profile("ci", settings.get_profile("ci"), derandomize=True, print_blob=True)
settings.register_profile("dev", settings.get_profile("default"), print_blob=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE") or ("ci" if "CI" in os.environ else "dev"))
