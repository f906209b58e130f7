"""API keys, TLS and limits, through the real clients: the unchanged PyPI
openpi-client (which sends ``Authorization: Api-Key``) over ``wss://``, and
the Python SDK over ``https://``, against a server with a certificate made
here by openssl."""

import subprocess

import numpy as np
import pytest
import websockets.exceptions
import websockets.sync.client
from openpi_client import msgpack_numpy, websocket_client_policy

import adawam_client
from conftest import Server
from test_openpi import libero_obs

KEY_A = "openpi-key-of-lab-a-0123456789"
KEY_B = "openpi-key-of-lab-b-9876543210"


@pytest.fixture(scope="module")
def certificate(tmp_path_factory):
    d = tmp_path_factory.mktemp("tls")
    cert, key = d / "cert.pem", d / "key.pem"
    subprocess.run(
        ["openssl", "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1",
         "-nodes", "-days", "1", "-subj", "/CN=localhost",
         "-addext", "subjectAltName=IP:127.0.0.1,DNS:localhost",
         "-keyout", str(key), "-out", str(cert)],
        check=True, capture_output=True,
    )
    return cert, key


@pytest.fixture(scope="module")
def secure(certificate):
    cert, key = certificate
    s = Server("--tls-cert", str(cert), "--tls-key", str(key),
               env={"ADAWAM_API_KEYS": f"lab-a:{KEY_A},lab-b:{KEY_B}"})
    assert s.tls
    yield s
    s.stop()


def assert_refused(secure, key):
    """openpi-client's handshake with `key` (None: no key) over wss:// is answered 401."""
    with pytest.raises(websockets.exceptions.InvalidStatus) as e:
        websocket_client_policy.WebsocketClientPolicy(host=f"wss://{secure.host}", port=secure.openpi_port, api_key=key)
    assert e.value.response.status_code == 401


def test_openpi_client_with_its_api_key_over_wss(secure, certificate, monkeypatch):
    # websockets builds its TLS context with ssl.create_default_context(),
    # which trusts SSL_CERT_FILE: how a user trusts a private CA.
    monkeypatch.setenv("SSL_CERT_FILE", str(certificate[0]))
    uri = f"wss://{secure.host}"
    policy = websocket_client_policy.WebsocketClientPolicy(host=uri, port=secure.openpi_port, api_key=KEY_A)
    out = policy.infer(libero_obs(np.random.default_rng(0)))
    assert out["actions"].shape == (16, 7)
    for key in (None, "openpi-key-nobody-has-000000"):
        assert_refused(secure, key)


def test_openpi_handshakes_over_wss_are_all_answered(secure, certificate, monkeypatch):
    # While the server sent TLS 1.3 session tickets, about 1 in 480 of these
    # handshakes stalled for 10 s (server/api/src/tls.rs, docs/security.md);
    # 400 in a row would have caught it with probability ~0.57.
    monkeypatch.setenv("SSL_CERT_FILE", str(certificate[0]))
    for _ in range(400):
        assert_refused(secure, "openpi-key-nobody-has-000000")


def test_python_sdk_with_an_api_key_over_https(secure, certificate):
    cert = str(certificate[0])
    with adawam_client.Client(secure.http, api_key=KEY_A, ca_cert=cert) as a:
        assert "lab-a" not in repr(a) and KEY_A not in repr(a)
        session = a.create_session("put the red cube in the basket", mode="action_only")
        rgb = np.zeros((64, 64, 3), dtype=np.uint8)
        chunk = session.act({"front": rgb, "wrist": rgb}, np.zeros(8, dtype=np.float32))
        assert chunk.actions.shape == (16, 7)
        with adawam_client.Client(secure.http, api_key=KEY_B, ca_cert=cert) as b:
            with pytest.raises(adawam_client.NotFound):
                b.session(session.id).act({"front": rgb, "wrist": rgb}, np.zeros(8, dtype=np.float32))
        with adawam_client.Client(secure.http, ca_cert=cert, retries=1) as nobody:
            with pytest.raises(adawam_client.Unauthenticated):
                nobody.create_session("put the red cube in the basket")
    with pytest.raises(adawam_client.ConnectError):
        # The system roots do not know the self-signed certificate.
        adawam_client.Client(secure.http, api_key=KEY_A, retries=1).model_info()


def test_openpi_limits_on_message_size_and_prompt_length():
    s = Server("--max-body-bytes", "100000", "--max-prompt-chars", "40")
    try:
        rng = np.random.default_rng(1)
        # 2 x 160x160x3 images: ~154 KB, over the 100 KB message limit (and
        # under twice it, where the WebSocket layer would just drop the line).
        conn = websockets.sync.client.connect(f"ws://{s.host}:{s.openpi_port}", max_size=None)
        conn.recv()  # metadata
        big = libero_obs(rng)
        for k in ("observation/image", "observation/wrist_image"):
            big[k] = rng.integers(0, 256, (160, 160, 3), dtype=np.uint8)
        conn.send(msgpack_numpy.packb(big))
        assert "over the limit of 100000" in conn.recv()  # the error text, as openpi sends errors
        with pytest.raises(websockets.exceptions.ConnectionClosed) as e:
            conn.recv()
        assert e.value.rcvd is not None and e.value.rcvd.code == 1009  # message too big
        # A prompt over the limit is named in the openpi error text.
        policy = websocket_client_policy.WebsocketClientPolicy(host=s.host, port=s.openpi_port)
        small = {
            "observation/image": np.zeros((64, 64, 3), dtype=np.uint8),
            "observation/wrist_image": np.zeros((64, 64, 3), dtype=np.uint8),
            "observation/state": np.zeros(8, dtype=np.float32),
            "prompt": "x" * 41,
        }
        with pytest.raises(RuntimeError, match="prompt: 41 characters"):
            policy.infer(small)
        # The server goes on serving.
        small["prompt"] = "put the red cube in the basket"
        policy = websocket_client_policy.WebsocketClientPolicy(host=s.host, port=s.openpi_port)
        assert policy.infer(small)["actions"].shape == (16, 7)
    finally:
        s.stop()
