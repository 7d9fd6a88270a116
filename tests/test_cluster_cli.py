"""``utm4d cluster`` and ``utm4d serve --bus`` through the real CLI: bad options are one line and exit
2, cluster.json lists every component, a component with other settings is refused, SIGINT stops
everything (exit 0, no process left)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from utm4d.cluster.launcher import free_port


def utm4d(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "utm4d.cli", *args], capture_output=True, text=True, timeout=timeout)


@pytest.mark.parametrize("args, needle", [
    (["serve", "--role", "monitor"], "--bus and --role go together"),
    (["serve", "--bus", "http://127.0.0.1:4222", "--role", "gateway"], "--bus: expected nats://"),
    (["serve", "--bus", "nats://127.0.0.1:1", "--role", "monitor", "--tile-size", "0"], "--tile-size"),
    (["serve", "--bus", "nats://127.0.0.1:1", "--role", "monitor", "--id", "a.b"], "--id"),
    (["cluster", "--monitors", "0"], "--monitors"),
    (["cluster", "--replicas", "3"], "--replicas"),
    (["cluster", "--cluster-max-speed", "-1"], "--cluster-max-speed"),
])
def test_bad_cluster_options_are_one_line(args, needle, tmp_path):
    r = utm4d(*args, "--tokens", str(tmp_path / "t.yaml"))
    assert r.returncode == 2 and needle in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert not (tmp_path / "t.yaml").exists()


def test_cluster_json_settings_check_and_sigint(tmp_path):
    data, port = tmp_path / "c", free_port()
    proc = subprocess.Popen([sys.executable, "-m", "utm4d.cli", "cluster", "--data-dir", str(data), "--port", str(port),
                             "--gateways", "1", "--monitors", "1", "--tokens", str(tmp_path / "tokens.yaml"),
                             "--delta", "20"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while not (data / "cluster.json").exists():
            assert proc.poll() is None and time.monotonic() < deadline, proc.stderr.read() if proc.stderr else ""
            time.sleep(0.1)
        info = json.loads((data / "cluster.json").read_text())
        roles = sorted(c["role"] for c in info["components"])
        assert roles == ["gateway", "monitor", "nats"]
        by_role = {c["role"]: c for c in info["components"]}
        assert by_role["gateway"]["port"] == port and by_role["nats"]["port"] > 0
        assert (data / "nats").is_dir()
        # a monitor with another safety distance than the cluster's is refused, in one line
        r = utm4d("serve", "--bus", info["nats"], "--role", "monitor", "--delta", "99")
        assert r.returncode == 2 and "--delta: 99.0 differs from the cluster's 20.0" in r.stderr, r.stderr
        # a second member with a live member's id is refused
        r = utm4d("serve", "--bus", info["nats"], "--role", "monitor", "--delta", "20", "--id", "m0")
        assert r.returncode == 2 and "--id m0: a live monitor already has this id" in r.stderr, r.stderr
        pids = [c["pid"] for c in info["components"]]
        proc.send_signal(signal.SIGINT)
        assert proc.wait(60) == 0
        for pid in pids:  # everything it started is gone
            with pytest.raises(ProcessLookupError):
                os.kill(pid, 0)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
