"""Starts the real didsee daemon binary for the tests."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "python"))


def didsee_bin() -> str:
    env = os.environ.get("DIDSEE_BIN")
    if env:
        return env
    for profile in ("debug", "release"):
        candidate = REPO / "target" / profile / "didsee"
        if candidate.exists():
            return str(candidate)
    pytest.fail("didsee binary not found: run `cargo build -p didsee-service` or set DIDSEE_BIN")


class Daemon:
    def __init__(self, service: str, *args: str):
        self.service = service
        self.proc = subprocess.Popen(
            [didsee_bin(), "serve", "--service", service,
             *(() if "--backend" in args else ("--backend", "fill")), *args],
            stdout=subprocess.PIPE,
            env={**os.environ, "DIDSEE_LOG": "warn"},
            text=True,
        )
        line = self.proc.stdout.readline()
        if "ready" not in line:
            self.stop()
            pytest.fail(f"daemon did not start: {line!r}")

    def stop(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()


@pytest.fixture(scope="module")
def daemon(request):
    d = Daemon(f"didsee-pytest/{os.getpid()}/{request.module.__name__}")
    yield d
    d.stop()
