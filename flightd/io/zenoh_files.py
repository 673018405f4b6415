"""Checks of a Zenoh JSON5 config's TLS files and of a MAVLink URL's exposure, for ``flightd check``.

Threads: any (pure functions of their arguments and the files they name; nothing is opened on the
network). The Zenoh config is parsed by Zenoh itself (``zenoh.Config.from_file``), so a file that
passes here is one the daemon's session can load; the TLS files are checked for what makes a
session fail at start or, worse, fall back to something unintended: missing or unreadable files,
files that are not PEM, a TLS endpoint without the certificate it needs.
"""

from __future__ import annotations

import base64
import binascii
import ipaddress
import json
import os
import re
import stat

#: Zenoh's TLS settings that name a file: key path -> ("certificate" | "private key").
TLS_FILE_KEYS = {
    "transport/link/tls/root_ca_certificate": "certificate",
    "transport/link/tls/listen_certificate": "certificate",
    "transport/link/tls/listen_private_key": "private key",
    "transport/link/tls/connect_certificate": "certificate",
    "transport/link/tls/connect_private_key": "private key",
}

_PEM_RE = re.compile(r"-----BEGIN ([A-Z0-9 ]+)-----\s*([A-Za-z0-9+/=\s]+?)\s*-----END \1-----", re.MULTILINE)
_KEY_LABELS = {"PRIVATE KEY", "RSA PRIVATE KEY", "EC PRIVATE KEY"}
#: a PEM file larger than this is not a certificate chain or a key
_MAX_PEM_BYTES = 1 << 20


def _json(cfg, key: str):
    try:
        return json.loads(cfg.get_json(key))
    except Exception:
        return None


def _endpoints(value) -> list[str]:
    """Zenoh endpoints as a flat list: a list, or a per-mode map ``{router: [...], peer: [...]}``."""
    if isinstance(value, list):
        return [str(e) for e in value]
    if isinstance(value, dict):
        return [str(e) for eps in value.values() if isinstance(eps, list) for e in eps]
    return []


def pem_problem(path: str, kind: str) -> str:
    """Why ``path`` is not a usable PEM ``kind`` ("certificate" or "private key"); "" if it is."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return f"file not found: {path}"
    except OSError as exc:
        return f"cannot stat {path}: {exc.strerror}"
    if not stat.S_ISREG(st.st_mode):
        return f"not a regular file: {path}"
    if st.st_size > _MAX_PEM_BYTES:
        return f"{path} is {st.st_size} bytes, too large for a PEM {kind}"
    try:
        with open(path, "rb") as f:
            raw = f.read()
    except OSError as exc:
        return f"cannot read {path}: {exc.strerror}"
    try:
        text = raw.decode("ascii")
    except UnicodeDecodeError:
        return f"{path} is not PEM text (binary; DER files must be converted to PEM)"
    blocks = _PEM_RE.findall(text)
    if not blocks:
        return f"{path} holds no PEM block (-----BEGIN ...-----)"
    for label, body in blocks:
        try:
            base64.b64decode("".join(body.split()), validate=True)
        except (binascii.Error, ValueError):
            return f"{path}: the PEM block {label!r} is not valid base64"
    labels = [label for label, _ in blocks]
    if kind == "certificate":
        if "CERTIFICATE" not in labels:
            return f"{path} holds no certificate (found {', '.join(sorted(set(labels)))})"
        if any(lb in _KEY_LABELS or lb == "ENCRYPTED PRIVATE KEY" for lb in labels):
            return f"{path} holds a private key next to the certificate: keep keys in their own file"
        return ""
    if "ENCRYPTED PRIVATE KEY" in labels or "Proc-Type: 4,ENCRYPTED" in text:
        return f"{path} is an encrypted private key: Zenoh cannot ask for its passphrase"
    keys = [lb for lb in labels if lb in _KEY_LABELS]
    if not keys:
        return f"{path} holds no private key (found {', '.join(sorted(set(labels)))})"
    if len(keys) > 1:
        return f"{path} holds {len(keys)} private keys, Zenoh expects one"
    if st.st_mode & stat.S_IROTH:
        return f"{path}: private key readable by every user (mode {stat.S_IMODE(st.st_mode):o}): chmod o-r"
    return ""


def zenoh_config_problems(path: str) -> list[tuple[str, str]]:
    """Problems of the Zenoh JSON5 config ``path`` as ``(key_path, why)``; empty if none.

    ``key_path`` is Zenoh's (``transport/link/tls/root_ca_certificate``), or ``""`` for the file
    as a whole (missing, unreadable, rejected by Zenoh's parser). Checked: the file parses as a
    Zenoh config; every TLS file it names is an absolute path to a readable PEM file of the right
    kind (certificates hold a CERTIFICATE block, keys one unencrypted private key not readable
    by every user); TLS endpoints come with what they need (``root_ca_certificate`` to verify
    the other side instead of the public web roots; a listen certificate and key to listen on
    ``tls/``; a client certificate and key where ``enable_mtls`` is on).
    """
    import zenoh

    try:
        with open(path, "rb"):
            pass
    except FileNotFoundError:
        return [("", f"file not found: {path}")]
    except OSError as exc:
        return [("", f"cannot read {path}: {exc.strerror}")]
    try:
        cfg = zenoh.Config.from_file(path)
    except Exception as exc:  # Zenoh's parser names the position and the key it rejects
        return [("", f"not a valid Zenoh JSON5 config: {exc}")]

    probs: list[tuple[str, str]] = []
    base = os.path.dirname(os.path.abspath(path))
    set_keys = {}
    for key, kind in TLS_FILE_KEYS.items():
        value = _json(cfg, key)
        if value is None:
            continue
        set_keys[key] = value
        if not isinstance(value, str) or not value:
            probs.append((key, f"must be a file path, got {value!r}"))
            continue
        if not os.path.isabs(value):
            # Zenoh opens it relative to the process's working directory (/ under systemd).
            probs.append(
                (key, f"relative path {value!r}: give an absolute one (e.g. {os.path.join(base, value)})")
            )
            continue
        why = pem_problem(value, kind)
        if why:
            probs.append((key, why))

    tls = "transport/link/tls/"
    listen_tls = [e for e in _endpoints(_json(cfg, "listen/endpoints")) if e.startswith("tls/")]
    connect_tls = [e for e in _endpoints(_json(cfg, "connect/endpoints")) if e.startswith("tls/")]
    mtls = _json(cfg, tls + "enable_mtls") is True
    if (listen_tls or connect_tls or mtls) and tls + "root_ca_certificate" not in set_keys:
        probs.append(
            (
                tls + "root_ca_certificate",
                "TLS is used but no CA is given: the other side would be checked against the public "
                "web's roots instead of the fleet's CA",
            )
        )
    if listen_tls:
        for key in ("listen_certificate", "listen_private_key"):
            if tls + key not in set_keys:
                probs.append((tls + key, f"required to listen on {listen_tls[0]}"))
    if mtls and connect_tls:
        for key in ("connect_certificate", "connect_private_key"):
            if tls + key not in set_keys:
                probs.append((tls + key, f"enable_mtls: the router asks {connect_tls[0]} for a certificate"))
    for a, b in (
        ("listen_certificate", "listen_private_key"),
        ("connect_certificate", "connect_private_key"),
    ):
        if (tls + a in set_keys) != (tls + b in set_keys):
            have, missing = (a, b) if tls + a in set_keys else (b, a)
            probs.append((tls + missing, f"{have} is set, so {missing} is needed too"))
    return probs


_MAV_URL_RE = re.compile(r"^(udpin|udpout|tcpin|tcpout|udp|tcp|serial)://(.*)$")
#: MAVSDK schemes that bind a local socket (MAVSDK's legacy ``udp://`` means ``udpin://``).
_LISTENING = {"udpin", "udp", "tcpin"}


def _is_loopback(host: str) -> bool:
    host = host.strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def mavlink_url_warning(url: str) -> str:
    """A warning when the MAVSDK URL ``url`` exposes the autopilot link beyond this machine; "" if not.

    Listening (``udpin://``, legacy ``udp://``, ``tcpin://``) on a non-loopback address
    (``0.0.0.0``, ``[::]``, an interface's address, a host name) lets anything that reaches that
    address command the autopilot: MAVLink has no authentication unless signing is set up end to
    end (see docs/security.md). Sending (``udpout://``, ``tcpout://``, ``tcp://``) to a remote
    address puts the link on a network, too. ``serial://`` and loopback addresses are private.
    A URL that is not a MAVSDK URL at all gives "" (the config check reports that itself).
    """
    m = _MAV_URL_RE.match(url.strip()) if isinstance(url, str) else None
    if not m or m.group(1) == "serial":
        return ""
    scheme, hostport = m.group(1), m.group(2)
    host = hostport.rpartition(":")[0] if ":" in hostport else hostport
    if _is_loopback(host):
        return ""
    if scheme in _LISTENING:
        where = "every interface" if host in ("", "0.0.0.0", "[::]", "::") else f"{host!r}"
        return (
            f"{url} listens on {where}, not loopback: anything that can reach it can command the "
            "autopilot (MAVLink is unauthenticated); use serial:// or a 127.0.0.1 endpoint on the "
            "companion computer (docs/security.md)"
        )
    return (
        f"{url} sends MAVLink to {host!r} over the network, not loopback: the autopilot link can be "
        "read and spoofed there; use serial:// or a 127.0.0.1 endpoint (docs/security.md)"
    )
