"""Ray clusters for tests: started in temporary directories, dashboards bound to 127.0.0.1,
token authentication on, and always shut down with every process they started.

(Ray's node processes keep this machine's own address: with ``node_ip_address=127.0.0.1`` the
head's in-process GCS client still dials the machine's address and never connects.)"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

import ray

VENV_BIN = str(Path(sys.executable).parent)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def auth_env() -> dict:
    """Token authentication for a test cluster (kept on, as Ray 2.60's default); conftest.py
    sets the session's token before Ray is imported."""
    return {"RAY_AUTH_MODE": "token",
            "RAY_AUTH_TOKEN": os.environ.get("RAY_AUTH_TOKEN") or uuid.uuid4().hex}


def _pids_with(text: str) -> list[int]:
    pids = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            cmd = Path(f"/proc/{entry}/cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        if text in cmd and int(entry) != os.getpid():
            pids.append(int(entry))
    return pids


def kill_processes_with(text: str, grace: float = 5.0) -> None:
    """SIGTERM, then SIGKILL, every process whose command line mentions ``text``."""
    for sig in (signal.SIGTERM, signal.SIGKILL):
        for pid in _pids_with(text):
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, sig)
        deadline = time.time() + grace
        while _pids_with(text) and time.time() < deadline:
            time.sleep(0.2)


@contextlib.contextmanager
def temp_ray_dir():
    path = tempfile.mkdtemp(prefix="mtdray", dir="/tmp")  # short: socket paths have limits
    try:
        yield path
    finally:
        kill_processes_with(path)
        shutil.rmtree(path, ignore_errors=True)


@contextlib.contextmanager
def local_cluster(workers: int = 2, cpus_per_worker: int = 2, head_cpus: int = 0,
                  worker_resources: dict | None = None):
    """A head and ``workers`` worker nodes on this machine (``ray.cluster_utils.Cluster``),
    with this process connected as the driver; ``worker_resources``: custom resources of
    every worker (none on the head)."""
    from ray.cluster_utils import Cluster

    cluster = None
    os.makedirs("/tmp/ray", exist_ok=True)  # Cluster writes the head's address there
    with temp_ray_dir() as tmp:
        try:
            cluster = Cluster(initialize_head=True, head_node_args={
                "num_cpus": head_cpus, "include_dashboard": False, "temp_dir": tmp})
            nodes = [cluster.add_node(num_cpus=cpus_per_worker, resources=worker_resources)
                     for _ in range(workers)]
            ray.init(address=cluster.address, log_to_driver=False)
            cluster.wait_for_nodes()
            yield cluster, [n.node_id for n in nodes]
        finally:
            ray.shutdown()
            if cluster is not None:
                cluster.shutdown()


@contextlib.contextmanager
def ray_start_head(num_cpus: int = 2):
    """``ray start --head`` in a temporary directory; yields (dashboard URL, env for clients)."""
    with temp_ray_dir() as tmp:
        port, dash = free_port(), free_port()
        env = dict(os.environ)
        env.update(auth_env())
        env["PATH"] = VENV_BIN + os.pathsep + env.get("PATH", "")
        env.pop("RAY_ADDRESS", None)
        cmd = [os.path.join(VENV_BIN, "ray"), "start", "--head", f"--port={port}",
               f"--temp-dir={tmp}", f"--num-cpus={num_cpus}",
               "--include-dashboard=true", "--dashboard-host=127.0.0.1",
               f"--dashboard-port={dash}", "--disable-usage-stats",
               # free ports for the node's agents: the defaults (e.g. 52365) clash with any
               # other Ray node on this machine, and the job agent then never registers
               f"--dashboard-agent-listen-port={free_port()}",
               f"--dashboard-agent-grpc-port={free_port()}",
               f"--metrics-export-port={free_port()}",
               f"--runtime-env-agent-port={free_port()}"]
        subprocess.run(cmd, env=env, check=True, capture_output=True, timeout=120)
        try:
            yield f"http://127.0.0.1:{dash}", env
        finally:
            kill_processes_with(tmp)
