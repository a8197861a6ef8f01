"""Training on a real two-node Ray cluster on loopback: a head node (the driver's) and a second
node that alone has the `fleetrl_worker` resource, so the env runner must be placed there; one
iteration trains and exports. The same commands start a cluster on real machines
(training/README.md)."""

import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

TRAINING = Path(__file__).resolve().parents[1]
RAY = Path(sys.executable).parent / "ray"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run(cmd, **kw) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, capture_output=True, text=True, timeout=300, **kw)


def stop_cluster(marks: list[str]) -> None:
    """Stops this cluster's processes only (`ray stop` would stop every Ray on the machine)."""
    for sig in (signal.SIGTERM, signal.SIGKILL):
        for pid in Path("/proc").iterdir():
            if not pid.name.isdigit() or int(pid.name) == os.getpid():
                continue
            try:
                cmdline = (pid / "cmdline").read_bytes().replace(b"\0", b" ").decode()
            except OSError:
                continue
            if any(m in cmdline for m in marks):
                try:
                    os.kill(int(pid.name), sig)
                except OSError:
                    pass
        time.sleep(2)


def test_one_iteration_with_env_runners_on_the_second_node(tmp_path):
    port = free_port()
    address = f"127.0.0.1:{port}"
    # Ray's socket paths must stay short (107 bytes): its own folder right under /tmp.
    temp = tempfile.mkdtemp(prefix="fleetrl-ray-", dir="/tmp")
    # Ray 2.61 starts clusters with token authentication: every node and client needs the
    # cluster's token. This cluster's own token lives in its temporary folder, so nothing comes
    # from (or is left in) ~/.ray.
    token = Path(temp) / "auth_token"
    token.write_text(secrets.token_hex(32))
    token.chmod(0o600)
    env = {
        **os.environ,
        "RAY_USAGE_STATS_ENABLED": "0",
        "RAY_AUTH_MODE": "token",
        "RAY_AUTH_TOKEN_PATH": str(token),
    }
    env.pop("RAY_ADDRESS", None)
    env.pop("RAY_AUTH_TOKEN", None)
    marks = [temp, f"127.0.0.1:{port}", f"gcs_server_port={port}", f"--port={port}"]
    try:
        head = run(
            [
                str(RAY),
                "start",
                "--head",
                f"--port={port}",
                "--node-ip-address=127.0.0.1",
                "--num-cpus=1",
                f"--temp-dir={temp}",
                "--include-dashboard=false",
            ],
            env=env,
        )
        assert head.returncode == 0, head.stdout + head.stderr
        worker = run(
            [
                str(RAY),
                "start",
                f"--address={address}",
                "--node-ip-address=127.0.0.1",
                "--num-cpus=2",
                '--resources={"fleetrl_worker": 2}',
            ],
            env=env,
        )
        assert worker.returncode == 0, worker.stdout + worker.stderr
        nodes = run(
            [
                sys.executable,
                "-c",
                f"import json, ray; ray.init(address={address!r}, log_to_driver=False);"
                "print(json.dumps([[n['NodeID'], 'fleetrl_worker' in n['Resources']]"
                " for n in ray.nodes() if n['Alive']]))",
            ],
            env=env,
        )
        assert nodes.returncode == 0, nodes.stderr
        alive = json.loads(nodes.stdout.strip().splitlines()[-1])
        assert len(alive) == 2, alive
        second = [node for node, has in alive if has]
        assert len(second) == 1, alive

        done = run(
            [
                sys.executable,
                str(TRAINING / "train.py"),
                "--smoke",
                "--iterations",
                "1",
                "--out-dir",
                str(tmp_path),
                "--address",
                address,
                "--env-runners",
                "1",
                "--env-runner-resource",
                "fleetrl_worker",
            ],
            env=env,
        )
        out = done.stdout + done.stderr
        assert done.returncode == 0, out[-4000:]
        assert f"env runners on nodes: {second}" in done.stdout, out[-4000:]
        assert (tmp_path / "chicago-loop-1500x25-seed0" / "policy.onnx").exists()
    finally:
        stop_cluster(marks)
        shutil.rmtree(temp, ignore_errors=True)
