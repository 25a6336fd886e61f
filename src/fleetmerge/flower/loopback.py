"""A real Flower deployment on this machine: a SuperLink and one SuperNode per robot on loopback,
TLS and node authentication on, each process started by its id in its own session and stopped when
the block ends.

It is what a deployment across machines runs, with every address at 127.0.0.1: the deployment tests
and ``perf/flower_overhead.py --deployed`` use it, and so can a user who wants to see a deployed run
before setting one up on robots (``docs/flower.md``, "Deploy")::

    with loopback(Path("/tmp/fleet"), robots=3) as link:
        deploy.submit_run(deploy.write_app(Path("/tmp/fleet/app"), settings).parent, link.address,
                          link.certs / "ca.crt")
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

from fleetmerge.flower import deploy

HOST = "127.0.0.1"


def free_port() -> int:
    """A TCP port nothing listens on now."""
    with socket.socket() as s:
        s.bind((HOST, 0))
        return int(s.getsockname()[1])


def wait_port(port: int, timeout: float = 60.0) -> None:
    """Return once something listens on ``port``; ``TimeoutError`` after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex((HOST, port)) == 0:
                return
        time.sleep(0.3)
    raise TimeoutError(f"nothing listens on {HOST}:{port}")


def stop(proc: subprocess.Popen[bytes]) -> None:
    """Stop ``proc`` and its children (its own session) by its process id."""
    if proc.poll() is not None:
        return
    try:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    except ProcessLookupError:
        pass


def partition_node(robot: int) -> str:
    """A robot's ``--node-config`` when it holds its partition of the run's benchmark."""
    return f"partition-id={robot}"


@dataclass
class Loopback:
    """A SuperLink and one SuperNode per robot, all on loopback, TLS and node auth on."""

    root: Path
    port: int
    env: dict[str, str]
    node_config: Callable[[int], str] = partition_node
    """A robot's ``--node-config``: by default, its partition of the run's benchmark."""
    link: subprocess.Popen[bytes] | None = None
    nodes: dict[int, subprocess.Popen[bytes]] = field(default_factory=dict)

    @property
    def address(self) -> str:
        return f"{HOST}:{self.port}"

    @property
    def certs(self) -> Path:
        return self.root / "secrets"

    def spawn(self, args: list[str], log: str) -> subprocess.Popen[bytes]:
        """Start ``args`` in its own session, its output appended to ``root/log``."""
        with open(self.root / log, "ab") as out:  # the child keeps its own copy of the descriptor
            return subprocess.Popen(
                args, stdout=out, stderr=subprocess.STDOUT, env=self.env, start_new_session=True
            )

    def start_link(self) -> None:
        c = self.certs
        self.link = self.spawn(
            ["flower-superlink", "--ssl-ca-certfile", str(c / "ca.crt"),
             "--ssl-certfile", str(c / "server.crt"), "--ssl-keyfile", str(c / "server.key"),
             "--enable-supernode-auth", "--disable-runtime-dependency-installation",
             "--host", HOST, "--port", str(self.port)],
            "superlink.log",
        )  # fmt: skip
        wait_port(self.port)

    def start_node(self, robot: int) -> None:
        c = self.certs
        self.nodes[robot] = self.spawn(
            ["flower-supernode", "--superlink", self.address, "--root-certificates", str(c / "ca.crt"),
             "--auth-supernode-private-key", str(c / "nodes" / f"robot_{robot}"),
             "--node-config", self.node_config(robot), "--host", HOST, "--port", str(free_port())],
            f"supernode_{robot}.log",
        )  # fmt: skip

    def stop_all(self) -> None:
        for proc in self.nodes.values():
            stop(proc)
        if self.link is not None:
            stop(self.link)


@contextmanager
def loopback(
    root: Path, robots: int = 2, node_config: Callable[[int], str] | None = None
) -> Iterator[Loopback]:
    """A SuperLink and ``robots`` registered SuperNodes under ``root`` (certificates, keys, logs and
    ``FLWR_HOME``), stopped when the block ends. ``FLWR_HOME`` is set in this process too while the
    block runs (the control client: ``deploy.submit_run``)."""
    root.mkdir(parents=True, exist_ok=True)
    bin_dir = str(Path(sys.executable).parent)
    env = {**os.environ, "FLWR_HOME": str(root / "flwr_home"), "PATH": f"{bin_dir}:{os.environ['PATH']}"}
    before = os.environ.get("FLWR_HOME")
    os.environ["FLWR_HOME"] = env["FLWR_HOME"]
    link = Loopback(root, free_port(), env)
    if node_config is not None:
        link.node_config = node_config
    deploy.write_tls_certificates(link.certs, hosts=(HOST, "localhost"))
    keys = deploy.write_node_keys(link.certs / "nodes", robots)
    try:
        link.start_link()
        for robot, (_, public) in enumerate(keys):
            deploy.register_node(link.address, link.certs / "ca.crt", public, name=f"robot-{robot}")
            link.start_node(robot)
        yield link
    finally:
        link.stop_all()
        if before is None:
            os.environ.pop("FLWR_HOME", None)
        else:
            os.environ["FLWR_HOME"] = before
