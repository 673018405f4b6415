"""flightd.io.zenoh_files: the TLS file checks of a Zenoh config and the MAVLink exposure warning."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import pytest

from flightd.io.zenoh_files import mavlink_url_warning, pem_problem, zenoh_config_problems

REPO = Path(__file__).resolve().parent.parent
TLS = "transport/link/tls/"


@pytest.fixture(scope="module")
def pems(tmp_path_factory) -> Path:
    """One host's certificate directory made by scripts/make-test-certs.sh (ca.pem cert.pem key.pem)."""
    if shutil.which("openssl") is None:
        pytest.skip("openssl not installed: cannot make test certificates")
    out = tmp_path_factory.mktemp("tls")
    script = REPO / "scripts" / "make-test-certs.sh"
    subprocess.run(["sh", str(script), str(out), "uav1"], check=True, capture_output=True, timeout=60)
    return out / "uav1"


def _client(tmp_path: Path, tls: dict, connect: str = "tls/127.0.0.1:7447") -> str:
    """A client config connecting to ``connect`` with the TLS settings ``tls`` (JSON values)."""
    cfg = {
        "mode": "client",
        "connect": {"endpoints": [connect]},
        "transport": {"link": {"tls": {k: v if isinstance(v, bool) else str(v) for k, v in tls.items()}}},
    }
    p = tmp_path / "z.json5"
    p.write_text(json.dumps(cfg))
    return str(p)


def _good(pems: Path) -> dict:
    return {
        "root_ca_certificate": pems / "ca.pem",
        "connect_certificate": pems / "cert.pem",
        "connect_private_key": pems / "key.pem",
        "enable_mtls": True,
    }


def test_the_shipped_configs_pass_with_real_certificates(pems, tmp_path):
    for name in ("router-secure.json5", "client-secure.json5"):
        text = (REPO / "configs" / "zenoh" / name).read_text().replace("/etc/flightd/tls", str(pems))
        (tmp_path / name).write_text(text)
        assert zenoh_config_problems(str(tmp_path / name)) == []
    assert zenoh_config_problems(str(REPO / "configs" / "zenoh" / "open-loopback.json5")) == []
    # as shipped, the paths name a deployed host's files: missing here, and said so per key
    probs = dict(zenoh_config_problems(str(REPO / "configs" / "zenoh" / "client-secure.json5")))
    assert set(probs) == {
        TLS + "root_ca_certificate",
        TLS + "connect_certificate",
        TLS + "connect_private_key",
    }
    assert all("file not found: /etc/flightd/tls/" in why for why in probs.values())


def test_a_file_that_is_not_a_zenoh_config(tmp_path):
    assert zenoh_config_problems(str(tmp_path / "none.json5")) == [
        ("", f"file not found: {tmp_path / 'none.json5'}")
    ]
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: ")
    [(key, why)] = zenoh_config_problems(str(bad))
    assert key == "" and "not a valid Zenoh JSON5 config" in why
    unknown = tmp_path / "unknown.json5"
    unknown.write_text('{ transport: { link: { tls: { root_ca: "/x" } } } }')
    [(key, why)] = zenoh_config_problems(str(unknown))
    assert key == "" and "not a valid Zenoh JSON5 config" in why


def test_each_tls_file_is_checked(pems, tmp_path):
    junk = tmp_path / "junk.pem"
    junk.write_text("hello\n")
    key_in_cert = tmp_path / "both.pem"
    key_in_cert.write_text((pems / "cert.pem").read_text() + (pems / "key.pem").read_text())
    open_key = tmp_path / "open-key.pem"
    open_key.write_text((pems / "key.pem").read_text())
    os.chmod(open_key, 0o644)
    cases = {
        "root_ca_certificate": (tmp_path / "missing.pem", "file not found"),
        "connect_certificate": (pems / "key.pem", "holds no certificate"),
        "connect_private_key": (pems / "cert.pem", "holds no private key"),
    }
    for key, (value, why) in cases.items():
        probs = zenoh_config_problems(_client(tmp_path, dict(_good(pems), **{key: value})))
        assert len(probs) == 1 and probs[0][0] == TLS + key and why in probs[0][1], (key, probs)
    for value, why in (
        (junk, "no PEM block"),
        (tmp_path, "not a regular file"),
        (key_in_cert, "private key next to the certificate"),
        ("ca.pem", "relative path"),
    ):
        probs = zenoh_config_problems(_client(tmp_path, dict(_good(pems), root_ca_certificate=value)))
        assert len(probs) == 1 and probs[0][0] == TLS + "root_ca_certificate" and why in probs[0][1], probs
    probs = zenoh_config_problems(_client(tmp_path, dict(_good(pems), connect_private_key=open_key)))
    assert probs == [(TLS + "connect_private_key", pem_problem(str(open_key), "private key"))]
    assert "readable by every user" in probs[0][1]
    assert zenoh_config_problems(_client(tmp_path, _good(pems))) == []


def test_pem_problem_refuses_encrypted_keys_and_bad_base64(tmp_path):
    enc = tmp_path / "enc.pem"
    enc.write_text("-----BEGIN ENCRYPTED PRIVATE KEY-----\nAAAA\n-----END ENCRYPTED PRIVATE KEY-----\n")
    os.chmod(enc, 0o600)
    assert "encrypted private key" in pem_problem(str(enc), "private key")
    bad = tmp_path / "bad.pem"
    bad.write_text("-----BEGIN CERTIFICATE-----\nAAA\n-----END CERTIFICATE-----\n")
    assert "not valid base64" in pem_problem(str(bad), "certificate")
    binary = tmp_path / "der.pem"
    binary.write_bytes(b"\x30\x82\x01\xff")
    assert "not PEM text" in pem_problem(str(binary), "certificate")


def test_tls_endpoints_need_their_files(pems, tmp_path):
    # a TLS client without the fleet's CA would trust the public web's roots
    no_ca = {k: v for k, v in _good(pems).items() if k != "root_ca_certificate"}
    assert [k for k, _ in zenoh_config_problems(_client(tmp_path, no_ca))] == [TLS + "root_ca_certificate"]
    # mutual TLS without a client certificate
    no_cert = {"root_ca_certificate": pems / "ca.pem", "enable_mtls": True}
    assert sorted(k for k, _ in zenoh_config_problems(_client(tmp_path, no_cert))) == [
        TLS + "connect_certificate",
        TLS + "connect_private_key",
    ]
    # a certificate without its key
    half = {k: v for k, v in _good(pems).items() if k != "connect_private_key"}
    probs = zenoh_config_problems(_client(tmp_path, half))
    assert [k for k, _ in probs] == [TLS + "connect_private_key"] * 2  # mtls needs it; the pair too
    # listening on tls/ needs a server certificate
    lst = tmp_path / "listen.json5"
    lst.write_text(
        f'{{ mode: "router", listen: {{ endpoints: ["tls/127.0.0.1:7447"] }}, '
        f'transport: {{ link: {{ tls: {{ root_ca_certificate: "{pems / "ca.pem"}" }} }} }} }}'
    )
    assert sorted(k for k, _ in zenoh_config_problems(str(lst))) == [
        TLS + "listen_certificate",
        TLS + "listen_private_key",
    ]


@pytest.mark.parametrize(
    "url, warns",
    [
        ("udpin://127.0.0.1:14540", ""),
        ("udpin://127.3.2.1:14540", ""),
        ("udpin://[::1]:14540", ""),
        ("tcpout://127.0.0.1:5760", ""),
        ("serial:///dev/ttyAMA0:921600", ""),
        ("not a url", ""),
        ("udpin://0.0.0.0:14540", "listens on every interface"),
        ("udp://:14540", "listens on every interface"),
        ("udpin://[::]:14540", "listens on every interface"),
        ("udpin://192.168.1.20:14540", "listens on '192.168.1.20'"),
        ("tcpin://px4.local:5760", "listens on 'px4.local'"),
        ("udpout://10.0.0.2:14550", "sends MAVLink to '10.0.0.2'"),
        ("tcpout://10.0.0.2:5760", "sends MAVLink to '10.0.0.2'"),
    ],
)
def test_mavlink_url_warning(url, warns):
    got = mavlink_url_warning(url)
    if warns:
        assert warns in got and url in got and "docs/security.md" in got
    else:
        assert got == ""
