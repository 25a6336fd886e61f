"""Deployment helpers: TLS certificates, SuperNode keys, the Flower app directory, run submission.

Nothing here installs anything: the app directory declares no dependencies (fleetmerge and flwr
are installed on every machine beforehand), the SuperLink runs with
``--disable-runtime-dependency-installation`` and SuperNodes never get
``--allow-runtime-dependency-installation``. Certificates and keys go into a directory outside
git (default ``~/.config/fleetmerge/flower``); the private keys are written with mode 0600.
"""

from __future__ import annotations

import datetime
import ipaddress
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID

from fleetmerge.flower.settings import FlowerSettings

DEFAULT_SECRETS = Path.home() / ".config" / "fleetmerge" / "flower"
_SKEW = datetime.timedelta(minutes=5)
_VALID = datetime.timedelta(days=365)


def _write_private(path: Path, key: ec.EllipticCurvePrivateKey, fmt: serialization.PrivateFormat) -> None:
    path.write_bytes(key.private_bytes(serialization.Encoding.PEM, fmt, serialization.NoEncryption()))
    path.chmod(0o600)


def _name(common: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common)])


def write_tls_certificates(
    directory: Path, hosts: Sequence[str] = ("127.0.0.1", "localhost")
) -> dict[str, Path]:
    """A CA and a SuperLink server certificate for ``hosts`` (IPs or DNS names), valid 1 year.

    Writes ``ca.crt``, ``ca.key``, ``server.crt``, ``server.key``; returns their paths. Give the
    SuperLink ``--ssl-ca-certfile ca.crt --ssl-certfile server.crt --ssl-keyfile server.key`` and
    every SuperNode ``--root-certificates ca.crt``.
    """
    directory.mkdir(parents=True, exist_ok=True)
    now = datetime.datetime.now(datetime.UTC)
    ca_key = ec.generate_private_key(ec.SECP384R1())
    ca = (
        x509.CertificateBuilder().subject_name(_name("fleetmerge CA")).issuer_name(_name("fleetmerge CA"))
        .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
        .not_valid_before(now - _SKEW).not_valid_after(now + _VALID)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .sign(ca_key, hashes.SHA256())
    )  # fmt: skip
    server_key = ec.generate_private_key(ec.SECP384R1())
    names: list[x509.GeneralName] = []
    for host in hosts:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            names.append(x509.DNSName(host))
    server = (
        x509.CertificateBuilder().subject_name(_name(hosts[0])).issuer_name(ca.subject)
        .public_key(server_key.public_key()).serial_number(x509.random_serial_number())
        .not_valid_before(now - _SKEW).not_valid_after(now + _VALID)
        .add_extension(x509.SubjectAlternativeName(names), critical=False)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .sign(ca_key, hashes.SHA256())
    )  # fmt: skip
    paths = {name: directory / name for name in ("ca.crt", "ca.key", "server.crt", "server.key")}
    paths["ca.crt"].write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    paths["server.crt"].write_bytes(server.public_bytes(serialization.Encoding.PEM))
    _write_private(paths["ca.key"], ca_key, serialization.PrivateFormat.TraditionalOpenSSL)
    _write_private(paths["server.key"], server_key, serialization.PrivateFormat.TraditionalOpenSSL)
    return paths


def write_node_keys(directory: Path, robots: int) -> list[tuple[Path, Path]]:
    """One P-384 key pair per robot: ``robot_<i>`` (PEM private) and ``robot_<i>.pub`` (OpenSSH public)."""
    directory.mkdir(parents=True, exist_ok=True)
    pairs = []
    for i in range(robots):
        key = ec.generate_private_key(ec.SECP384R1())
        private, public = directory / f"robot_{i}", directory / f"robot_{i}.pub"
        _write_private(private, key, serialization.PrivateFormat.OpenSSH)
        public.write_bytes(
            key.public_key().public_bytes(serialization.Encoding.OpenSSH, serialization.PublicFormat.OpenSSH)
        )
        pairs.append((private, public))
    return pairs


def _toml_value(value: object) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)
    text = str(value).replace("\\", "\\\\").replace('"', '\\"')
    return f'"{text}"'


def write_app(directory: Path, settings: FlowerSettings) -> Path:
    """A Flower app directory (``pyproject.toml`` only) naming fleetmerge's ServerApp and ClientApp.

    Its run config defaults are ``settings``; it declares no dependencies, so building and running
    it never installs anything.
    """
    directory.mkdir(parents=True, exist_ok=True)
    config = "\n".join(f"{k} = {_toml_value(v)}" for k, v in settings.to_user_config().items())
    text = f"""[build-system]
requires = ["hatchling"]
build-backend = "hatchling.build"

[project]
name = "fleetmerge-flower"
version = "0.1.0"
description = "fleetmerge fleet on Flower (the code is the installed fleetmerge package)"
license = "MIT"
dependencies = []

[tool.hatch.build.targets.wheel]
packages = ["."]

[tool.flwr.app]
publisher = "fleetmerge"

[tool.flwr.app.components]
serverapp = "fleetmerge.flower.server_app:app"
clientapp = "fleetmerge.flower.client_app:app"

[tool.flwr.app.config]
{config}
"""
    path = directory / "pyproject.toml"
    path.write_text(text)
    return path


def app_next_steps(directory: Path, robots: int, on_robots: bool = False) -> str:
    """How to run the app in ``directory`` (a fleet of ``robots``): on Flower's local simulation,
    whose virtual SuperNodes belong to the local SuperLink (2 unless it is told otherwise, since
    Flower 1.32), so a run gives it one per robot; or on a deployment. A fleet ``on_robots`` (its
    robots hold their files) runs on a deployment only, each SuperNode naming its file."""
    submit = f"fleetmerge flower submit {directory} --superlink HOST:PORT --ca ca.crt"
    if on_robots:
        return "\n".join(
            [
                f"the {robots} robots hold their files: start one SuperNode per robot i with its own file,",
                "  flower-supernode ... --node-config 'dataset=\"/path/to/file.hdf5\" robot=i'",
                f"then: {submit}",
            ]
        )
    return "\n".join(
        [
            f"run it on Flower's local simulation, one virtual SuperNode per robot ({robots}):",
            f"  cd {directory} && flwr run . --federation-config num-supernodes={robots} --stream",
            f"or set the local SuperLink's size once (flwr federation simulation-config --num-supernodes "
            f"{robots}), then plain `flwr run .`; the local SuperLink keeps running in the background "
            "(stop it by its process id)",
            f"on a deployment: {submit}",
        ]
    )


CONNECTION = "fleetmerge"
"""The name of the SuperLink connection in the Flower CLI configuration fleetmerge writes."""


def flwr_home(address: str, ca: Path | None) -> Path:
    """A ``FLWR_HOME`` of fleetmerge's own (under :func:`secrets_dir`) whose ``config.toml`` names
    the SuperLink at ``address`` as the connection :data:`CONNECTION` (TLS with ``ca``, or insecure
    without); the user's own ``~/.flwr`` is left as it is. This is the Flower CLI's documented
    configuration file (``[superlink.<name>]`` with ``address`` and ``root-certificates``)."""
    home = secrets_dir() / "flwr-home" / "".join(c if c.isalnum() else "-" for c in address)
    home.mkdir(parents=True, exist_ok=True)
    lines = [
        "[superlink]",
        f'default = "{CONNECTION}"',
        "",
        f"[superlink.{CONNECTION}]",
        f"address = {_toml_value(address)}",
    ]
    lines.append(f"root-certificates = {_toml_value(str(Path(ca).resolve()))}" if ca else "insecure = true")
    (home / "config.toml").write_text("\n".join(lines) + "\n")
    return home


def flwr_cli(
    arguments: Sequence[str], address: str, ca: Path | None, timeout: float = 300.0
) -> dict[str, object]:
    """Run Flower's public CLI (``flwr ...``) against the SuperLink at ``address`` and return its JSON
    output (``--format json``); a failure raises ``RuntimeError`` with what the CLI said."""
    import json
    import shutil
    import subprocess
    import sys

    local = Path(sys.executable).with_name("flwr")
    executable = str(local) if local.exists() else shutil.which("flwr")
    if executable is None:
        raise RuntimeError(
            "the Flower CLI (flwr) is not installed here: pip install 'flwr[simulation]==1.42.0'"
        )
    env = {**os.environ, "FLWR_HOME": str(flwr_home(address, ca))}
    command = [executable, *arguments, CONNECTION, "--format", "json"]
    done = subprocess.run(command, env=env, capture_output=True, text=True, timeout=timeout, check=False)
    start = done.stdout.find("{")
    try:
        answer = json.loads(done.stdout[start:]) if start >= 0 else {}
    except json.JSONDecodeError:
        answer = {}
    if done.returncode != 0 or answer.get("success") is False or not answer:
        said = (done.stderr.strip() or done.stdout.strip())[-1500:]
        raise RuntimeError(
            f"`flwr {' '.join(arguments)}` against {address} failed (exit {done.returncode}): {said}"
        )
    return dict(answer)


def submit_run(
    app_dir: Path,
    address: str,
    ca: Path | None,
    overrides: Mapping[str, str | int | float | bool] | None = None,
) -> int:
    """Start a run of the app in ``app_dir`` on the SuperLink at ``address`` with ``flwr run``;
    returns the run id. ``overrides``: run config keys to change (``fleet.rounds``)."""
    flags = [f"--run-config={key}={_toml_value(value)}" for key, value in (overrides or {}).items()]
    answer = flwr_cli(["run", str(Path(app_dir).resolve()), *flags], address, ca)
    run_id = answer.get("run-id")
    if run_id is None:
        raise RuntimeError(f"the SuperLink at {address} did not start the run: {answer}")
    return int(str(run_id))


def register_node(address: str, ca: Path | None, public_key: Path, name: str | None = None) -> int:
    """Register a SuperNode's public key with a SuperLink started with ``--enable-supernode-auth``,
    with ``flwr supernode register``; returns the node id."""
    named = ["--name", name] if name else []
    answer = flwr_cli(["supernode", "register", str(Path(public_key).resolve()), *named], address, ca)
    return int(str(answer["node-id"]))


def secrets_dir() -> Path:
    """Where certificates and keys go: ``$FLEETMERGE_FLOWER_SECRETS`` or ``~/.config/fleetmerge/flower``."""
    return Path(os.environ.get("FLEETMERGE_FLOWER_SECRETS", DEFAULT_SECRETS))
