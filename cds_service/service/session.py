"""Zenoh sessions from the ``[zenoh]`` configuration (the only place that builds a zenoh config)."""

from __future__ import annotations

import dataclasses
import json
import re
import threading
import time
from pathlib import Path

from ..config import ZenohSection
from ..errors import ConfigError

__all__ = ["zenoh_config", "endpoints_text", "open_session", "peer_of", "wait_for_subscriber", "free_loopback_port"]


def _zenoh():
    try:
        import zenoh
    except ImportError as exc:  # pragma: no cover - depends on the installed extras
        raise ImportError("the service needs eclipse-zenoh: pip install 'cds_service[service]'") from exc
    return zenoh


def free_loopback_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (for embedded sessions in tests and benchmarks)."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def zenoh_config(section: ZenohSection):
    """A ``zenoh.Config``: the JSON5 file if any, then mode, endpoints and scouting from ``section``."""
    zenoh = _zenoh()
    section.check_tls()
    if section.config_file:
        try:
            config = zenoh.Config.from_file(section.config_file)
        except Exception as exc:  # zenoh raises its own error type with the parse reason
            raise ConfigError(f"[zenoh] config_file = {section.config_file!r}: {exc}") from None
    else:
        config = zenoh.Config()
    config.insert_json5("mode", json.dumps(section.mode))
    if section.mode != "client":
        config.insert_json5("listen/endpoints", json.dumps(section.listen))
    config.insert_json5("connect/endpoints", json.dumps(section.connect))
    config.insert_json5("scouting/multicast/enabled", json.dumps(section.multicast_scouting))
    config.insert_json5("scouting/gossip/enabled", json.dumps(section.gossip_scouting))
    for key, zenoh_key in (
        ("tls_root_ca", "root_ca_certificate"),
        ("tls_certificate", "listen_certificate"),
        ("tls_private_key", "listen_private_key"),
        ("tls_client_certificate", "connect_certificate"),
        ("tls_client_private_key", "connect_private_key"),
    ):
        if getattr(section, key):
            config.insert_json5(f"transport/link/tls/{zenoh_key}", json.dumps(getattr(section, key)))
    if section.tls_enable_mtls:
        config.insert_json5("transport/link/tls/enable_mtls", "true")
    return config


def endpoints_text(section: ZenohSection) -> str:
    """``mode M[, listen [...]], connect [...]``: the listeners named only where the session opens them (not in client mode)."""
    listens = f", listen {section.listen}" if section.mode != "client" and section.listen else ""
    return f"mode {section.mode}{listens}, connect {section.connect}"


def open_session(section: ZenohSection):
    """Open a zenoh session; a clear :class:`ConfigError` when an endpoint cannot be used."""
    zenoh = _zenoh()
    try:
        return zenoh.open(zenoh_config(section))
    except ConfigError:
        raise
    except Exception as exc:
        said = _without_sources(str(exc).splitlines()[0])
        hint = _taken_hint(said) or refusal_hint(section)
        raise ConfigError(
            f"cannot open a zenoh session ({endpoints_text(section)}): {said.rstrip('.!')}.{' ' + hint if hint else ''}"
        ) from None


def _without_sources(text: str) -> str:
    """zenoh's message without the Rust source locations it appends (`` at /.../tcp.rs:61.``)."""
    return re.sub(r"\s+at \S+\.rs:\d+\.?", "", text)


def _taken_hint(said: str) -> str:
    """What to do when a listen endpoint's port is taken; empty otherwise."""
    if "Address already in use" not in said:
        return ""
    return (
        "Another process listens there (a second `cds serve`?): stop it, or listen on another port"
        " (--listen tcp/127.0.0.1:PORT, the others connecting to it)."
    )


def _answers(endpoint: str, timeout_s: float = 1.0, *, tls: bool = False) -> bool:
    """Whether the listener at a ``tcp/`` or ``tls/`` endpoint accepts a connection (``tls``: and completes a TLS handshake)."""
    import socket
    import ssl

    host, _, port = endpoint.partition("/")[2].split("#", 1)[0].rpartition(":")
    host = host.strip("[]")
    try:
        with socket.create_connection((host, int(port)), timeout=timeout_s) as raw:
            if tls:
                probe = ssl.create_default_context()
                probe.check_hostname, probe.verify_mode = False, ssl.CERT_NONE  # a ClientHello, no data; trusts nothing
                probe.wrap_socket(raw, server_hostname=host or None).close()
            return True
    except (OSError, ValueError):  # ssl.SSLError is an OSError: a plain listener does not answer a ClientHello
        return False


def _listens(endpoint: str) -> bool | None:
    """Whether something accepts TCP connections at a ``tcp/`` or ``tls/`` endpoint (None: another kind)."""
    scheme, _, address = endpoint.partition("/")
    if scheme not in ("tcp", "tls") or ":" not in address:
        return None
    return _answers(endpoint)


def refusal_hint(section: ZenohSection) -> str:
    """Why a client's session could not open, as far as one can tell from outside zenoh.

    zenoh says only "Unable to connect" whatever the cause; a TCP probe of each connect
    endpoint tells an absent router from one that refused the session, a TLS handshake
    tells a ``tcp/`` endpoint that is really TLS, and the settings tell a TLS endpoint
    without its CA. A wrong password and an unknown user look the same from here (the
    router closes the session without saying why).
    """
    if not section.connect:
        return ""
    listening = [e for e in section.connect if _listens(e)]
    if not listening:
        return f"Nothing accepts connections at {section.connect}: is the router (or `cds serve`) running there?"
    tls = [e for e in listening if e.startswith("tls/")]
    if tls and not section.tls_root_ca:
        return f"{tls[0]} is TLS but no tls_root_ca is set: the router's certificate cannot be verified."
    plain_to_tls = [e for e in listening if e.startswith("tcp/") and _answers(e, tls=True)]
    if plain_to_tls:
        return (
            f"{plain_to_tls[0]} answers in TLS: connect to tls/{plain_to_tls[0].partition('/')[2]}"
            " with tls_root_ca (a plain tcp/ session cannot open there)."
        )
    text = Path(section.config_file).read_text(errors="replace") if section.config_file else ""
    if "usrpwd" not in text:
        return (
            f"Something listens at {listening[0]} but refused the session: the router may require credentials"
            " (a config_file with transport.auth.usrpwd), TLS, or another CA."
        )
    return (
        f"The router at {listening[0]} refused the session: a wrong user or password, an identity it does not know,"
        " or (for tls/) a certificate it does not trust; zenoh does not say which."
    )


def peer_of(section: ZenohSection) -> ZenohSection:
    """Settings for a tool that joins the service: a Zenoh client of it, listening nowhere.

    With explicit ``connect`` endpoints (a router), those are used; otherwise the
    service's ``listen`` endpoints. Always client mode: the service (a peer or a
    router) forwards between its clients, so a recorder, a monitor or a viewer
    connected to it sees the robot's joint states and the operators' targets, which
    two Zenoh peers would not forward for one another.
    """
    connect = section.connect or section.listen
    return dataclasses.replace(section, mode="client", listen=[], connect=list(connect))


def wait_for_subscriber(publisher, timeout_s: float, stop: threading.Event | None = None) -> bool:
    """Wait until ``publisher`` has a matching subscriber (so a first message is not lost).

    Returns False after ``timeout_s`` s, or as soon as ``stop`` is set.
    """
    stop = stop or threading.Event()
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if publisher.matching_status.matching:
            return True
        if stop.wait(0.005):
            return False
    return False
