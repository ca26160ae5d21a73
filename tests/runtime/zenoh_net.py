"""Helpers for tests on real zenoh sessions on loopback: free ports, a session pool that closes
everything, waiting for a condition, and a throwaway PKI made with the `openssl` command."""

from __future__ import annotations

import shutil
import socket
import subprocess
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import zenoh

from vlaconf.runtime.fleet import TlsFiles, to_zenoh


def free_port() -> int:
    """A TCP port free on 127.0.0.1 now (each test listens on its own)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def non_loopback_ipv4() -> str | None:
    """An address of this host that is not on `lo` (None when it has none)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.connect(("192.0.2.1", 9))  # no packet is sent: this only picks the outgoing address
        except OSError:
            return None
        addr = str(s.getsockname()[0])
    return None if addr.startswith("127.") else addr


def wait_for(cond: Callable[[], bool], timeout_s: float = 10.0, what: str = "condition",
             on_fail: Callable[[], str] | None = None) -> None:
    """Poll `cond`; generous by default: the CI machine is shared, and only a failure waits it out."""
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            more = "" if on_fail is None else f": {on_fail()}"
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}{more}")
        time.sleep(0.005)


def send_until(send: Callable[[], object], cond: Callable[[], bool], what: str,
               timeout_s: float = 10.0) -> None:
    """Send, and send again every 20 ms until `cond` holds: leader readings travel with DROP
    congestion control, so a loaded machine may lose one; the tests check what arrives."""
    deadline = time.monotonic() + timeout_s
    while True:
        send()
        for _ in range(4):
            if cond():
                return
            time.sleep(0.005)
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s sending {what}")


class Sessions:
    """Opens zenoh sessions and closes them (and what was declared on them) at teardown."""

    def __init__(self) -> None:
        self._closers: list[Callable[[], Any]] = []

    def open(self, cfg: dict[str, Any]) -> zenoh.Session:
        s = zenoh.open(to_zenoh(cfg))
        self._closers.append(s.close)
        return s

    def later(self, closer: Callable[[], Any]) -> None:
        """Run `closer` at teardown, before the sessions it uses are closed."""
        self._closers.append(closer)

    def close(self) -> None:
        while self._closers:
            self._closers.pop()()


def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True, timeout=30)


def make_pki(root: Path, names: list[str], *, ca: str = "vlaconf-test-ca") -> dict[str, TlsFiles]:
    """A CA and one EC P-256 certificate per name (CN = name, SAN localhost and 127.0.0.1),
    valid one day, the same commands docs/telemetry.md gives for a lab."""
    if shutil.which("openssl") is None:
        pytest.skip("the openssl command is not installed (apt-get install openssl)")
    root.mkdir(parents=True, exist_ok=True)
    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    _openssl("req", "-x509", *ec, "-keyout", "ca.key", "-out", "ca.pem", "-days", "1", "-subj", f"/CN={ca}",
             "-addext", "basicConstraints=critical,CA:TRUE", "-addext", "keyUsage=critical,keyCertSign",
             cwd=root)
    ext = root / "node.ext"
    ext.write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\nbasicConstraints=CA:FALSE\n"
                   "extendedKeyUsage=serverAuth,clientAuth\n")
    out = {}
    for n in names:
        _openssl("req", *ec, "-keyout", f"{n}.key", "-out", f"{n}.csr", "-subj", f"/CN={n}", cwd=root)
        _openssl("x509", "-req", "-in", f"{n}.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
                 "-out", f"{n}.pem", "-days", "1", "-extfile", "node.ext", cwd=root)
        out[n] = TlsFiles(ca=root / "ca.pem", cert=root / f"{n}.pem", key=root / f"{n}.key")
    return out
