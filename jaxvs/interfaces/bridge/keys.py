"""ZeroMQ CURVE for the bridge: the keypair files (``jaxvs keys``), a server's keys
(:class:`Curve`), the server and client sides of a socket, and which endpoints may go without
(:func:`is_local_endpoint`: loopback and ``ipc://`` only)."""

from __future__ import annotations

import dataclasses
import ipaddress
import os

__all__ = ["Curve", "is_local_endpoint", "generate_keys"]


@dataclasses.dataclass(frozen=True)
class Curve:
    """ZeroMQ CURVE keys of a server: its secret certificate (from ``jaxvs keys``) and the folder
    of the public certificates of the clients allowed to connect."""

    server_secret: str
    clients: str


def is_local_endpoint(endpoint: str) -> bool:
    """True for ``ipc://``/``inproc://`` and ``tcp://`` on a loopback address (127.0.0.0/8,
    ::1, localhost); False for anything else, wildcards and interface names included."""
    if endpoint.startswith(("ipc://", "inproc://")):
        return True
    if not endpoint.startswith("tcp://"):
        return False
    host = endpoint[len("tcp://") :].rsplit(":", 1)[0]
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def generate_keys(directory: str, name: str) -> tuple[str, str]:
    """CURVE keypair files ``<name>.key`` (public) and ``<name>.key_secret`` in ``directory``."""
    import zmq.auth

    os.makedirs(directory, exist_ok=True)
    public, secret = zmq.auth.create_certificates(directory, name)
    os.chmod(secret, 0o600)
    return public, secret


def serve_curve(ctx, sock, curve: Curve):
    """Make ``sock`` (of the ZeroMQ context ``ctx``, not yet bound) a CURVE server that admits
    the clients of ``curve.clients``; returns the started authenticator (stop it with the
    socket).

    Raises:
      ValueError: the clients folder does not exist, or the server's file holds no secret key.
    """
    import zmq.auth
    from zmq.auth.thread import ThreadAuthenticator

    if not os.path.isdir(curve.clients):
        raise ValueError(f"curve clients folder {curve.clients!r} does not exist")
    public, secret = zmq.auth.load_certificate(curve.server_secret)
    if secret is None:
        raise ValueError(f"{curve.server_secret!r} holds no secret key")
    auth = ThreadAuthenticator(ctx)
    auth.start()
    auth.configure_curve(domain="*", location=curve.clients)
    sock.curve_secretkey = secret
    sock.curve_publickey = public
    sock.curve_server = True
    return auth


def connect_curve(sock, server_key: str, client_secret: str) -> None:
    """Make ``sock`` (not yet connected) a CURVE client of the server whose public certificate
    is ``server_key``, with this client's secret certificate ``client_secret``.

    Raises:
      ValueError: ``client_secret`` holds no secret key.
    """
    import zmq.auth

    server_public, _ = zmq.auth.load_certificate(server_key)
    public, secret = zmq.auth.load_certificate(client_secret)
    if secret is None:
        raise ValueError(f"{client_secret!r} holds no secret key")
    sock.curve_serverkey = server_public
    sock.curve_publickey = public
    sock.curve_secretkey = secret
