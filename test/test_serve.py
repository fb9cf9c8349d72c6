"""Policy server tests, on loopback only; every loop is bounded."""
import http.client
import json
import os
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import torch
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from torchrl_cdp import ContractiveDiffusionActor
from torchrl_cdp.data import ObservationNormStats
from torchrl_cdp.export import POLICY_FORMAT_VERSION, export_policy, load_policy
from torchrl_cdp.serve import (ERROR_CODES, PROTOCOL, ActionQueue, ObservationHistory, PolicyClient, PolicyClientError,
                               PolicyServer, PolicyServerError, ServeConfigError, check_bind_address, is_loopback,
                               packb, unpackb)
from torchrl_cdp.serve.__main__ import main, parse_args
from torchrl_cdp.serve.server import TOKEN_ENV

REPO = Path(__file__).resolve().parents[1]
OBS, ACT = 17, 6
LOOPBACK = "127.0.0.1"


@pytest.fixture(scope="module")
def policy_path(tmp_path_factory):
    torch.manual_seed(0)
    actor = ContractiveDiffusionActor(ACT, OBS, num_steps=5, action_low=-1.0, action_high=1.0,
                                      denoiser_kwargs=dict(hidden_dim=64))
    stats = ObservationNormStats(mean=torch.linspace(-1, 1, OBS), std=torch.linspace(0.5, 2, OBS))
    path = tmp_path_factory.mktemp("policy") / "policy.safetensors"
    return export_policy(actor, path, obs_stats=stats, action_scale=(-2.0, 2.0), metadata={"task": "test"})


@pytest.fixture(scope="module")
def policy(policy_path):
    return load_policy(policy_path)


@pytest.fixture(scope="module")
def server(policy):
    with PolicyServer(policy, port=0, deterministic=True, log_every_s=0, max_batch=8) as server:
        yield server


class SlowPolicy:
    """The policy with a delay before every call: makes batching and in-flight states observable."""

    def __init__(self, policy, delay: float):
        self._policy, self.delay = policy, delay

    def __getattr__(self, name):
        return getattr(self._policy, name)

    def act(self, *args, **kwargs):
        time.sleep(self.delay)
        return self._policy.act(*args, **kwargs)


def _expected(policy, obs):
    return policy.act(np.asarray(obs, dtype=np.float32), deterministic=True)


def _wait_for(condition, timeout=10.0):
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError("condition not met in time")
        time.sleep(0.01)


def test_protocol_encoding():
    arrays = [np.arange(6).astype(d).reshape(2, 3) for d in (np.float32, np.float64, np.int64, np.uint8, np.bool_)]
    arrays.append(np.arange(3, dtype=">f4"))
    for array in arrays:
        decoded = unpackb(packb({"x": array}))["x"]
        assert decoded.dtype == array.dtype and np.array_equal(decoded, array)
    # OpenPI's msgpack_numpy layout (bytes keys), read by our decoder
    openpi = msgpack.packb({"observation": {b"__ndarray__": True, b"data": np.ones(2, np.float32).tobytes(),
                                            b"dtype": "<f4", b"shape": (2,)}}, use_bin_type=True)
    assert np.array_equal(unpackb(openpi)["observation"], np.ones(2, np.float32))
    assert unpackb(packb({"s": np.float32(1.5)}))["s"] == np.float32(1.5)
    with pytest.raises(TypeError, match="numeric dtypes"):
        packb(np.array([object()]))


def test_handshake(server, policy):
    with PolicyClient(LOOPBACK, server.port) as client:
        meta = client.metadata
    assert meta["protocol"] == PROTOCOL and meta["protocol_version"] == 1
    assert meta["observation"] == {"shape": [OBS], "dtype": "float32"}
    assert meta["action"]["shape"] == [ACT] and meta["action"]["dtype"] == "float32"
    np.testing.assert_allclose(meta["action"]["low"], -2.0)
    assert meta["max_batch"] == 8 and meta["num_steps"] == 5 and meta["policy_format_version"] == POLICY_FORMAT_VERSION
    assert meta["policy_metadata"] == {"task": "test"} and meta["auth"] is False


def test_round_trip_matches_the_policy(server, policy):
    rng = np.random.default_rng(0)
    with PolicyClient(LOOPBACK, server.port) as client:
        single = rng.normal(size=OBS) * 3
        reply = client.infer({"observation": single})
        assert reply["action"].shape == (ACT,) and reply["action"].dtype == np.float32
        np.testing.assert_allclose(reply["action"], _expected(policy, single), atol=1e-5)
        batch = rng.normal(size=(5, OBS))
        np.testing.assert_allclose(client.infer({"observation": batch})["action"], _expected(policy, batch), atol=1e-5)
        assert set(reply["server_timing"]) == {"queue_ms", "infer_ms", "total_ms", "batch_rows", "batch_requests"}
        assert reply["server_timing"]["total_ms"] >= reply["server_timing"]["infer_ms"] > 0
        samples = client.infer({"observation": batch[:2]}, num_samples=3, deterministic=False)["action"]
        assert samples.shape == (2, 3, ACT) and np.abs(samples).max() <= 2.0 + 1e-5
        assert not np.allclose(samples[:, 0], samples[:, 1])  # random latents
        with pytest.raises(ValueError, match="infer takes"):
            client.infer({"obs": batch})


def test_concurrent_clients_no_lost_or_wrong_replies(server, policy):
    clients, requests = 4, 25
    rng = np.random.default_rng(1)
    # every client sends its own observations (batches of 1 or 2); all expected actions computed upfront
    plans = [[rng.normal(size=(1 + (j % 3 == 0), OBS)) + 10 * i for j in range(requests)] for i in range(clients)]
    expected = [[_expected(policy, obs) for obs in plan] for plan in plans]
    lost, wrong, errors = [0] * clients, [0] * clients, []

    def run(i):
        try:
            with PolicyClient(LOOPBACK, server.port, timeout=30) as client:
                for obs, want in zip(plans[i], expected[i]):
                    try:
                        got = client.infer({"observation": obs})["action"]
                    except (PolicyClientError, PolicyServerError):
                        lost[i] += 1
                        continue
                    wrong[i] += not np.allclose(got, want, atol=1e-5)
        except Exception as err:  # noqa: BLE001 - reported below
            errors.append(err)

    threads = [threading.Thread(target=run, args=(i,)) for i in range(clients)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(60)
    assert not errors and sum(lost) == 0 and sum(wrong) == 0, (errors, lost, wrong)


def test_micro_batching_gathers_concurrent_requests(policy):
    max_batch, clients = 4, 6
    slow = SlowPolicy(policy, delay=0.2)
    rng = np.random.default_rng(2)
    obs = rng.normal(size=(clients, OBS))
    replies = [None] * clients
    with PolicyServer(slow, port=0, deterministic=True, log_every_s=0, max_batch=max_batch,
                      batch_window_ms=50) as server:
        connections = [PolicyClient(LOOPBACK, server.port) for _ in range(clients)]

        def run(i):
            replies[i] = connections[i].infer({"observation": obs[i]})

        threads = [threading.Thread(target=run, args=(i,)) for i in range(clients)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(30)
        for connection in connections:
            connection.close()
        stats = server.stats()
    timings = [reply["server_timing"] for reply in replies]
    assert max(t["batch_requests"] for t in timings) >= 2  # one policy call served several requests
    assert max(t["batch_rows"] for t in timings) <= max_batch and stats["max_batch_rows"] <= max_batch
    assert stats["batches"] < clients and stats["requests"] == clients
    for i, reply in enumerate(replies):
        np.testing.assert_allclose(reply["action"], _expected(policy, obs[i]), atol=1e-5)


def _fuzz_cases(rng, max_message_bytes):
    """Frames the server must refuse with an error reply: (description, frame)."""
    good = np.zeros(OBS, np.float32)

    def array(data=good.tobytes(), dtype="<f4", shape=(OBS,)):
        return {b"__ndarray__": True, b"data": data, b"dtype": dtype, b"shape": list(shape)}

    def pack(obj):
        return msgpack.packb(obj, use_bin_type=True)

    cases = [("empty", b""), ("text frame", "hello"), ("nil", pack(None)), ("int", pack(3)), ("list", pack([1, 2])),
             ("str", pack("observation")), ("empty map", pack({})), ("int key", msgpack.packb({1: 2}, strict_types=False)),
             ("list observation", pack({"observation": [0.0] * OBS})),
             ("wrong shape", packb({"observation": np.zeros(OBS + 1, np.float32)})),
             ("wrong batch shape", packb({"observation": np.zeros((2, 3, OBS), np.float32)})),
             ("empty batch", packb({"observation": np.zeros((0, OBS), np.float32)})),
             ("too large batch", packb({"observation": np.zeros((9, OBS), np.float32)})),
             ("too many samples", packb({"observation": good, "options": {"num_samples": 9}})),
             ("int dtype", packb({"observation": np.zeros(OBS, np.int32)})),
             ("complex dtype", pack({"observation": array(np.zeros(OBS, np.complex64).tobytes(), "<c8")})),
             ("object dtype", pack({"observation": array(b"\0" * 8 * OBS, "|O")})),
             ("sub-array dtype", pack({"observation": array(dtype="(f8,(100000000,))")})),
             ("data too short", pack({"observation": array(good.tobytes()[:-1])})),
             ("huge shape", pack({"observation": array(shape=(10 ** 12, OBS))})),
             ("negative shape", pack({"observation": array(shape=(-1,))})),
             ("extra ndarray key", pack({"observation": {**array(), b"extra": 1}})),
             ("nan", packb({"observation": np.full(OBS, np.nan, np.float32)})),
             ("inf", packb({"observation": np.full((2, OBS), np.inf)})),
             ("float64 overflow", packb({"observation": np.full(OBS, 1e300)})),
             ("unknown key", packb({"observation": good, "action": good})),
             ("unknown type", packb({"type": "train"})),
             ("bad options", packb({"observation": good, "options": {"deterministic": "yes"}})),
             ("unknown option", packb({"observation": good, "options": {"solver": "ddim"}})),
             ("long request id", packb({"observation": good, "request_id": "x" * 1000})),
             ("float request id", packb({"observation": good, "request_id": 1.5})),
             ("deep nesting", b"\x91" * 3000 + b"\xc0"),
             ("trailing bytes", packb({"observation": good}) + b"\x00"),
             ("too large", packb({"observation": good, "request_id": 1}) + b"\0" * max_message_bytes)]
    for n in range(120):  # random bytes, and random bytes after a valid map header
        noise = rng.integers(0, 256, rng.integers(1, 300), dtype=np.uint8).tobytes()
        cases.append((f"random {n}", noise if n % 2 else b"\x81\xabobservation" + noise))
    return cases


def test_fuzz_malformed_messages_get_errors_and_the_server_stays_up(policy):
    max_message_bytes = 4096
    rng = np.random.default_rng(3)
    with PolicyServer(policy, port=0, deterministic=True, log_every_s=0, max_batch=8,
                      max_message_bytes=max_message_bytes) as server:
        with connect(f"ws://{LOOPBACK}:{server.port}", compression=None, proxy=None) as ws:
            unpackb(ws.recv(timeout=10))  # handshake
            for name, frame in _fuzz_cases(rng, max_message_bytes):
                ws.send(frame)
                reply = unpackb(ws.recv(timeout=10))
                assert "error" in reply and reply["error"]["code"] in ERROR_CODES, (name, reply)
                assert isinstance(reply["error"]["message"], str) and reply["error"]["message"], name
            ws.send(packb({"observation": np.zeros(OBS, np.float32), "request_id": "after-fuzz"}))
            reply = unpackb(ws.recv(timeout=10))
            assert reply["request_id"] == "after-fuzz" and reply["action"].shape == (ACT,)
            ws.send(packb({"observation": np.zeros((2, OBS)), "request_id": 7, "options": {"num_samples": 9}}))
            assert unpackb(ws.recv(timeout=10)) == {"request_id": 7, "error": {"code": "batch_too_large", "message": (
                "request asks for 18 actions (batch 2 x num_samples 9), more than max_batch=8")}}
        # beyond twice the limit the websocket layer closes the connection (1009); the server stays up
        with connect(f"ws://{LOOPBACK}:{server.port}", compression=None, proxy=None) as ws:
            ws.recv(timeout=10)
            ws.send(b"\0" * (3 * max_message_bytes))
            with pytest.raises(ConnectionClosed) as info:
                ws.recv(timeout=10)
            assert info.value.rcvd.code == 1009
        with PolicyClient(LOOPBACK, server.port) as client:
            assert client.infer({"observation": np.zeros(OBS)})["action"].shape == (ACT,)
            errors = client.stats()["errors"]
        assert errors["bad_message"] > 50 and errors["message_too_large"] == 1 and errors["non_finite"] == 3


def test_client_disconnecting_mid_request(policy):
    with PolicyServer(SlowPolicy(policy, delay=0.3), port=0, deterministic=True, log_every_s=0) as server:
        with connect(f"ws://{LOOPBACK}:{server.port}", compression=None, proxy=None) as polite:
            polite.recv(timeout=10)
            polite.send(packb({"observation": np.zeros(OBS, np.float32)}))
            _wait_for(lambda: server.stats()["in_flight"] == 1)
        # ... and left with a close handshake while the server computes
        _wait_for(lambda: server.stats()["dropped_replies"] == 1 and server.stats()["in_flight"] == 0)
        rude = socket.create_connection((LOOPBACK, server.port))  # raw TCP: request, then reset
        rude.sendall(b"GET / HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                     b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n")
        rude.recv(4096)
        payload = packb({"observation": np.zeros(OBS, np.float32)})
        assert len(payload) < 126  # one length byte; mask bit set with a zero mask
        rude.sendall(bytes([0x82, 0x80 | len(payload)]) + b"\0\0\0\0" + payload)
        _wait_for(lambda: server.stats()["in_flight"] == 1)
        rude.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))  # close = TCP reset
        rude.close()
        _wait_for(lambda: server.stats()["in_flight"] == 0 and server.stats()["connections_open"] == 0)
        assert server.stats()["dropped_replies"] == 2, server.stats()
        with PolicyClient(LOOPBACK, server.port) as client:
            obs = np.ones(OBS)
            np.testing.assert_allclose(client.infer({"observation": obs})["action"], _expected(policy, obs), atol=1e-5)
        # the server sees the client's close a moment after the client returns: wait, don't race it
        _wait_for(lambda: server.stats()["connections_open"] == 0)


def test_token_required_off_loopback(policy, monkeypatch, capsys):
    for host in ("127.0.0.1", "127.1.2.3", "::1", "[::1]", "localhost"):
        assert is_loopback(host)
        check_bind_address(host, None)
    for host in ("0.0.0.0", "::", "", "192.168.1.10", "example.com"):
        assert not is_loopback(host)
        with pytest.raises(ServeConfigError, match="without a token"):
            check_bind_address(host, None)
        check_bind_address(host, "secret")
    with pytest.raises(ServeConfigError, match="refusing to bind to '0.0.0.0' without a token"):
        PolicyServer(policy, host="0.0.0.0", port=0)  # refused before any socket is opened
    monkeypatch.delenv(TOKEN_ENV, raising=False)
    with pytest.raises(SystemExit) as info:
        parse_args(["--policy", "unused.safetensors", "--host", "0.0.0.0"])
    assert info.value.code == 2 and "--token" in capsys.readouterr().err
    assert parse_args(["--policy", "p", "--host", "0.0.0.0", "--token", "t"]).token == "t"
    monkeypatch.setenv(TOKEN_ENV, "from-env")
    assert parse_args(["--policy", "p", "--host", "0.0.0.0"]).token == "from-env"
    assert main(["--policy", "missing.safetensors"]) == 2
    assert "does not exist" in capsys.readouterr().err


def _http_get(port, path, token=None):
    connection = http.client.HTTPConnection(LOOPBACK, port, timeout=10)
    connection.request("GET", path, headers={"Authorization": f"Bearer {token}"} if token else {})
    response = connection.getresponse()
    body = response.read().decode()
    connection.close()
    return response.status, body


def test_token_mismatch_rejected(policy):
    with PolicyServer(policy, port=0, token="s3cret", log_every_s=0) as server:
        for token in (None, "wrong", "s3cret-but-longer"):
            with pytest.raises(PolicyServerError) as info:
                PolicyClient(LOOPBACK, server.port, token=token)
            assert info.value.code == "unauthorized"
        with PolicyClient(LOOPBACK, server.port, token="s3cret") as client:
            assert client.metadata["auth"] is True
            assert client.infer({"observation": np.zeros(OBS)})["action"].shape == (ACT,)
        openpi_style = {"Authorization": "Api-Key s3cret"}  # what openpi_client's WebsocketClientPolicy sends
        with connect(f"ws://{LOOPBACK}:{server.port}", additional_headers=openpi_style, compression=None, proxy=None) as ws:
            assert unpackb(ws.recv(timeout=10))["protocol"] == PROTOCOL
        assert _http_get(server.port, "/stats")[0] == 401
        status, body = _http_get(server.port, "/stats", token="s3cret")
        assert status == 200 and json.loads(body)["requests"] == 1 and json.loads(body)["errors"]["unauthorized"] == 4
        assert _http_get(server.port, "/healthz") == (200, "ok\n")


def test_stats(server):
    with PolicyClient(LOOPBACK, server.port) as client:
        before = client.stats()["requests"]
        for _ in range(3):
            client.infer({"observation": np.zeros(OBS)})
        stats = client.stats()
    assert stats["type"] == "stats" and stats["requests"] == before + 3
    assert stats["latency_ms"]["count"] >= 3 and 0 < stats["latency_ms"]["p50"] <= stats["latency_ms"]["max"]
    assert stats["connections_open"] >= 1 and stats["batches"] >= 3


def test_clean_shutdown_answers_in_flight_requests(policy):
    server = PolicyServer(SlowPolicy(policy, delay=0.5), port=0, deterministic=True, log_every_s=0).start()
    client = PolicyClient(LOOPBACK, server.port)
    replies = []
    thread = threading.Thread(target=lambda: replies.append(client.infer({"observation": np.ones(OBS)})))
    thread.start()
    _wait_for(lambda: server.stats()["in_flight"] == 1)
    server.stop()  # what SIGINT / SIGTERM do in the CLI
    thread.join(10)
    np.testing.assert_allclose(replies[0]["action"], _expected(policy, np.ones(OBS)), atol=1e-5)
    with pytest.raises(PolicyClientError, match="closed the connection"):
        client.infer({"observation": np.ones(OBS)})
    client.close()
    assert not server._thread.is_alive()
    with pytest.raises(PolicyClientError, match="cannot connect"):
        PolicyClient(LOOPBACK, server.port, timeout=2)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_cli_serves_and_stops_on_signals(policy_path, policy, sig):
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    env.pop(TOKEN_ENV, None)
    process = subprocess.Popen(
        [sys.executable, "-m", "torchrl_cdp.serve", "--policy", str(policy_path), "--port", "0", "--deterministic",
         "--num-threads", "1", "--log-every", "0.2"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO, env=env)
    try:
        line = process.stdout.readline()  # blocks until the server listens (or exits)
        assert line.startswith("torchrl_cdp.serve: listening on ws://127.0.0.1:"), (line, process.stderr.read())
        port = int(line.rsplit(":", 1)[1])
        with PolicyClient(LOOPBACK, port) as client:
            obs = np.linspace(-1, 1, OBS)
            np.testing.assert_allclose(client.infer({"observation": obs})["action"], _expected(policy, obs), atol=1e-5)
            time.sleep(0.3)  # one periodic log line
            process.send_signal(sig)
            assert process.wait(timeout=20) == 0
        stderr = process.stderr.read()
        assert "latency p50" in stderr and "shut down cleanly" in stderr, stderr
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
        process.stdout.close()
        process.stderr.close()


def test_cli_compile_serves_the_eager_actions(policy_path, policy):
    """--compile: the sampler compiles before the server listens; replies of one and of several observations are
    the eager policy's actions to float rounding."""
    process, port = _start_cli(policy_path, "--compile")
    try:
        with PolicyClient(LOOPBACK, port) as client:
            for obs in (np.linspace(-1, 1, OBS), np.linspace(-2, 2, 3 * OBS).reshape(3, OBS)):
                np.testing.assert_allclose(client.infer({"observation": obs})["action"], _expected(policy, obs),
                                           atol=1e-4)
    finally:
        stderr = _stop_cli(process)
    assert process.returncode == 0 and "sampler compiled in" in stderr, stderr


def test_ipv6_loopback(policy):
    try:
        server = PolicyServer(policy, host="::1", port=0, deterministic=True, log_every_s=0).start()
    except OSError as err:
        pytest.skip(f"no IPv6 loopback here: {err}")
    try:
        assert server.url == f"ws://[::1]:{server.port}"
        with PolicyClient("::1", server.port) as client:
            obs = np.zeros(OBS)
            np.testing.assert_allclose(client.infer({"observation": obs})["action"], _expected(policy, obs), atol=1e-5)
    finally:
        server.stop()


@pytest.mark.parametrize("module", ["protocol", "server", "client"])
def test_docstring_examples(module):
    import doctest
    import importlib

    result = doctest.testmod(importlib.import_module(f"torchrl_cdp.serve.{module}"),
                             optionflags=doctest.NORMALIZE_WHITESPACE)
    assert result.attempted > 0 and result.failed == 0


# --- issue 12: hostile messages, connection cap, shutdown, batch window ---------------------------------------

def _start_cli(policy_path, *extra, preexec_fn=None):
    """``python -m torchrl_cdp.serve`` on a free loopback port: (process, port)."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1"}
    env.pop(TOKEN_ENV, None)
    process = subprocess.Popen(
        [sys.executable, "-m", "torchrl_cdp.serve", "--policy", str(policy_path), "--port", "0", "--deterministic",
         "--num-threads", "1", "--log-every", "0", *extra],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO, env=env, preexec_fn=preexec_fn)
    line = process.stdout.readline()
    if not line.startswith("torchrl_cdp.serve: listening on ws://127.0.0.1:"):
        process.kill()
        raise AssertionError(f"the server did not start: {line!r} {process.stderr.read()}")
    return process, int(line.rsplit(":", 1)[1])


def _stop_cli(process, sig=signal.SIGTERM) -> str:
    """Signal the server, wait for it, return its stderr."""
    try:
        if process.poll() is None:
            process.send_signal(sig)
        process.wait(timeout=30)
        return process.stderr.read()
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
        process.stdout.close()
        process.stderr.close()


def _peak_rss_mb(pid) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no VmHWM in /proc/PID/status")


def test_hostile_message_of_many_empty_maps_does_not_block_other_clients(policy_path):
    # 4 MiB (the default limit, not over it) of one msgpack array holding ~4.2 million empty maps: decoding all of
    # them took 1.7 s of the event loop and 300 MB; the server must refuse it after a bounded amount of work
    limit = 4 * 2 ** 20
    count = limit - 5
    hostile = b"\xdd" + count.to_bytes(4, "big") + b"\x80" * count
    assert len(hostile) == limit
    process, port = _start_cli(policy_path)
    try:
        latencies, stop = [], threading.Event()

        def concurrent_client():
            with PolicyClient(LOOPBACK, port, timeout=60) as client:
                while not stop.is_set() and len(latencies) < 10_000:  # bounded loop
                    start = time.perf_counter()
                    client.infer({"observation": np.zeros(OBS)})
                    latencies.append(time.perf_counter() - start)
                    time.sleep(0.005)

        thread = threading.Thread(target=concurrent_client)
        thread.start()
        _wait_for(lambda: len(latencies) >= 5, timeout=30)
        peak_before = _peak_rss_mb(process.pid)
        during_start = len(latencies)
        with connect(f"ws://{LOOPBACK}:{port}", compression=None, proxy=None, max_size=None) as ws:
            unpackb(ws.recv(timeout=30))
            replies = []
            for _ in range(3):
                ws.send(hostile)
                replies.append(unpackb(ws.recv(timeout=60)))
        time.sleep(0.1)
        during = latencies[during_start:]
        stop.set()
        thread.join(60)
        peak_after = _peak_rss_mb(process.pid)
    finally:
        stop.set()
        _stop_cli(process)
    assert len(during) >= 3, during
    # generous bounds: on main one such message held every other client for about 1.7 s and added 300 MB
    assert max(during) < 0.75, f"a concurrent request waited {1000 * max(during):.0f} ms"
    assert peak_after - peak_before < 100, f"peak RSS grew by {peak_after - peak_before:.0f} MB"
    for reply in replies:
        assert reply["error"]["code"] == "bad_message" and "objects" in reply["error"]["message"], reply


def test_connection_cap_refuses_extra_clients_cleanly(policy):
    with PolicyServer(policy, port=0, log_every_s=0, max_connections=3) as server:
        clients = [PolicyClient(LOOPBACK, server.port, timeout=10) for _ in range(3)]
        start = time.monotonic()
        with pytest.raises(PolicyClientError, match="HTTP 503.*max_connections=3"):
            PolicyClient(LOOPBACK, server.port, timeout=10)
        assert time.monotonic() - start < 5  # refused at once, not left to time out
        clients.pop().close()
        _wait_for(lambda: server.stats()["connections_open"] == 2)
        with PolicyClient(LOOPBACK, server.port, timeout=10) as client:
            assert client.infer({"observation": np.zeros(OBS)})["action"].shape == (ACT,)
        stats = server.stats()
        for client in clients:
            client.close()
    assert stats["errors"]["too_many_connections"] >= 1 and stats["max_connections"] == 3


def test_file_descriptor_exhaustion_is_refused_cleanly_with_bounded_logs(policy_path):
    import resource

    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if hard != resource.RLIM_INFINITY and hard < 256:
        pytest.skip(f"RLIMIT_NOFILE hard limit {hard} < 256")

    def limit_fds():
        resource.setrlimit(resource.RLIMIT_NOFILE, (256, hard))

    process, port = _start_cli(policy_path, "--log-level", "WARNING", preexec_fn=limit_fds)
    upgrade = (b"GET / HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
               b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n")
    flood, refused, failed = [], [], []
    try:
        for _ in range(300):  # more websocket connections than the server has file descriptors; stops at a failure
            sock = socket.socket()
            sock.settimeout(5)
            try:
                sock.connect((LOOPBACK, port))
                sock.sendall(upgrade)
                head = sock.recv(4096)
            except OSError as err:
                sock.close()
                failed.append(repr(err))
                break
            if head.startswith(b"HTTP/1.1 101"):
                flood.append(sock)
            else:
                refused.append(head)
                sock.close()
        start = time.monotonic()
        try:
            PolicyClient(LOOPBACK, port, timeout=8).close()
            outcome = "served"
        except PolicyClientError as err:
            outcome = str(err)
        refusal_s = time.monotonic() - start
        for sock in flood:
            sock.close()
        opened = len(flood)
        flood.clear()
        with PolicyClient(LOOPBACK, port, timeout=30) as client:  # back to normal once the flood is gone
            assert client.infer({"observation": np.zeros(OBS)})["action"].shape == (ACT,)
            cap = client.metadata["max_connections"]
    finally:
        for sock in flood:
            sock.close()
        stderr = _stop_cli(process)
    assert not failed and opened == cap and len(refused) == 300 - cap, (failed, opened, cap, len(refused))
    assert all(head.startswith(b"HTTP/1.1 503") and b"max_connections" in head for head in refused), refused[:1]
    assert "HTTP 503" in outcome and refusal_s < 5, (outcome, refusal_s)
    # on main: about 3000 tracebacks per second ('socket.accept() out of system resource')
    assert stderr.count("out of system resource") <= 5 and stderr.count("Traceback") == 0, stderr[-3000:]
    assert len(stderr) < 20_000, len(stderr)


def test_accept_errors_are_logged_at_most_once_per_interval(policy, caplog):
    import asyncio
    import errno

    server = PolicyServer(policy, port=0, log_every_s=0)
    loop = asyncio.new_event_loop()
    try:
        server._install_exception_handler(loop)
        with caplog.at_level("WARNING", logger="torchrl_cdp.serve"):
            for _ in range(1000):
                loop.call_exception_handler({"message": "socket.accept() out of system resource",
                                             "exception": OSError(errno.EMFILE, "Too many open files")})
    finally:
        loop.close()
    lines = [r for r in caplog.records if "accept" in r.getMessage()]
    assert len(lines) == 1 and lines[0].exc_info is None and "file descriptors" in lines[0].getMessage()


def test_shutdown_answers_pipelined_requests(policy):
    server = PolicyServer(SlowPolicy(policy, delay=0.3), port=0, deterministic=True, log_every_s=0).start()
    obs = [np.full(OBS, i, np.float32) for i in range(4)]
    try:
        with connect(f"ws://{LOOPBACK}:{server.port}", compression=None, proxy=None) as ws:
            unpackb(ws.recv(timeout=10))
            for i in range(4):  # pipelined: all sent before the first reply
                ws.send(packb({"observation": obs[i], "request_id": i}))
            _wait_for(lambda: server.stats()["in_flight"] == 1)
            time.sleep(0.1)  # the other three frames have reached the server
            stopper = threading.Thread(target=server.stop)
            stopper.start()  # what SIGINT / SIGTERM do in the CLI
            replies = [unpackb(ws.recv(timeout=20)) for _ in range(4)]
            with pytest.raises(ConnectionClosed) as info:
                ws.recv(timeout=20)
            stopper.join(30)
    finally:
        server.stop()
    for i, reply in enumerate(replies):
        assert reply.get("request_id") == i and "action" in reply, reply
        np.testing.assert_allclose(reply["action"], _expected(policy, obs[i]), atol=1e-5)
    assert info.value.rcvd.code == 1001


def test_cli_sigterm_answers_pipelined_requests(tmp_path, policy):
    torch.manual_seed(0)  # a policy slow enough that SIGTERM lands while the first request is computed
    actor = ContractiveDiffusionActor(ACT, OBS, num_steps=400, denoiser_kwargs=dict(hidden_dim=256))
    slow = load_policy(export_policy(actor, tmp_path / "slow.safetensors"))
    process, port = _start_cli(tmp_path / "slow.safetensors", "--max-batch", "32")
    batch = np.random.default_rng(0).normal(size=(32, OBS)).astype(np.float32)
    try:
        with connect(f"ws://{LOOPBACK}:{port}", compression=None, proxy=None) as ws:
            unpackb(ws.recv(timeout=30))
            start = time.perf_counter()
            for i in range(3):
                ws.send(packb({"observation": batch + i, "request_id": i}))
            time.sleep(0.05)
            process.send_signal(signal.SIGTERM)
            replies = [unpackb(ws.recv(timeout=60)) for _ in range(3)]
            elapsed = time.perf_counter() - start
    finally:
        stderr = _stop_cli(process)
    assert process.returncode == 0, stderr
    for i, reply in enumerate(replies):
        assert reply.get("request_id") == i and "action" in reply, (reply, elapsed)
        np.testing.assert_allclose(reply["action"], slow.act(batch + i, deterministic=True), atol=1e-4)


def test_batch_window_does_not_wait_for_idle_connections(policy):
    window_ms = 100.0  # large, so that waiting for it is unmistakable in the server's own timing
    with PolicyServer(policy, port=0, deterministic=True, log_every_s=0, batch_window_ms=window_ms) as server:
        idle = [PolicyClient(LOOPBACK, server.port) for _ in range(8)]
        with PolicyClient(LOOPBACK, server.port) as client:
            queue_ms = [client.infer({"observation": np.full(OBS, i)})["server_timing"]["queue_ms"] for i in range(6)]
        for connection in idle:
            connection.close()
    # on main each request waited the whole window because 8 other connections were open
    assert float(np.median(queue_ms)) < window_ms / 2, queue_ms


# --- issue 12: chunked policies and the client-side action queue -------------------------------------------------

def _numbered_chunks(horizon, action_dim=2):
    """A fake chunked policy: query q answers chunk[j] = 100 q + j (every action dimension), and counts queries."""
    calls = []

    def policy(observation):
        q = len(calls)
        calls.append(observation)
        return np.repeat((100.0 * q + np.arange(horizon))[:, None], action_dim, axis=1)

    return policy, calls


def test_action_queue_receding_horizon():
    policy, calls = _numbered_chunks(horizon=5)
    queue = ActionQueue(policy, action_steps=3)
    executed = [queue(t)[0] for t in range(8)]
    assert executed == [0, 1, 2, 100, 101, 102, 200, 201]
    assert calls == [0, 3, 6] and queue.num_queries == 3 and len(queue.latencies_ms) == 3
    queue.reset()  # a new episode queries at once
    assert queue(99)[0] == 300 and calls[-1] == 99
    one_action = ActionQueue(lambda obs: np.array([obs, -obs], np.float32), action_steps=1)  # an unchunked policy
    assert [one_action(t).tolist() for t in range(3)] == [[0, 0], [1, -1], [2, -2]]
    with pytest.raises(ValueError, match="horizon >= action_steps=6"):
        ActionQueue(_numbered_chunks(horizon=5)[0], action_steps=6)(0)
    with pytest.raises(ValueError, match="action_steps must be an int >= 1"):
        ActionQueue(policy, action_steps=0)
    with pytest.raises(ValueError, match="temporal_ensemble_coef"):
        ActionQueue(policy, action_steps=1, temporal_ensemble_coef=float("nan"))


@pytest.mark.parametrize("coef", [0.0, 0.01, 0.5])
def test_action_queue_temporal_ensembling(coef):
    horizon, steps = 4, 10
    policy, calls = _numbered_chunks(horizon)
    queue = ActionQueue(policy, action_steps=1, temporal_ensemble_coef=coef)
    for t in range(steps):
        got = queue(t)
        # chunks queried at steps q = max(0, t - horizon + 1) .. t all cover step t; chunk q says 100 q + (t - q)
        starts = np.arange(max(0, t - horizon + 1), t + 1)
        weights = np.exp(-coef * np.arange(len(starts)))  # oldest first, ACT's exp(-m i)
        want = (weights * (100.0 * starts + (t - starts))).sum() / weights.sum()
        np.testing.assert_allclose(got, [want, want], rtol=1e-6)
    assert len(calls) == steps
    # every 2 steps, chunks of 4: two chunks cover most steps
    policy, calls = _numbered_chunks(horizon)
    queue = ActionQueue(policy, action_steps=2, temporal_ensemble_coef=coef)
    got = [float(queue(t)[0]) for t in range(4)]
    w = np.exp(-coef * np.arange(2))
    assert got[:2] == [0.0, 1.0] and len(calls) == 2
    np.testing.assert_allclose(got[2:], [(w[0] * 2 + w[1] * 100) / w.sum(), (w[0] * 3 + w[1] * 101) / w.sum()])


def test_observation_history():
    history = ObservationHistory(3)
    assert history.reset(np.array([1.0])).tolist() == [[1.0]] * 3
    history.append([2.0])
    assert history.append([3.0]).tolist() == [[1.0], [2.0], [3.0]]
    assert history.append([4.0]).tolist() == [[2.0], [3.0], [4.0]]
    with pytest.raises(ValueError, match="steps must be an int >= 1"):
        ObservationHistory(0)


@pytest.fixture(scope="module")
def chunked_policy_path(tmp_path_factory):
    torch.manual_seed(1)  # observation history 2 x 5, action chunks 6 x 3 (the imitation example's layout)
    actor = ContractiveDiffusionActor((6, 3), (2, 5), num_steps=4, action_low=-1.0, action_high=1.0,
                                      denoiser_type="residual_mlp", denoiser_kwargs=dict(hidden_dim=32))
    path = tmp_path_factory.mktemp("chunked") / "chunked.safetensors"
    return export_policy(actor, path, action_scale=(-3.0, 3.0))


def test_chunked_policy_reply_carries_the_chunk_and_the_queue_runs_it(chunked_policy_path):
    policy = load_policy(chunked_policy_path)
    rng = np.random.default_rng(4)
    observations = [rng.normal(size=5).astype(np.float32) for _ in range(7)]
    with PolicyServer(policy, port=0, deterministic=True, log_every_s=0) as server:
        with PolicyClient(LOOPBACK, server.port) as client:
            assert client.metadata["action"]["shape"] == [6, 3] and client.metadata["action"]["chunk_horizon"] == 6
            assert client.metadata["observation"]["shape"] == [2, 5]
            history = ObservationHistory(2)
            window = history.reset(observations[0])
            reply = client.infer({"observation": window})
            assert reply["action"].shape == (6, 3)  # the whole chunk, raw units
            np.testing.assert_allclose(reply["action"], _expected(policy, window), atol=1e-5)
            queue = ActionQueue(client, action_steps=4)
            history.reset(observations[0])
            windows, executed = [], []
            for t, obs in enumerate(observations):
                window = history.append(obs) if t else history.get()
                windows.append(window)
                executed.append(queue(window))
    assert queue.num_queries == 2 and queue.last_reply["action"].shape == (6, 3)
    want = np.concatenate([_expected(policy, windows[0])[:4], _expected(policy, windows[4])[:3]])
    np.testing.assert_allclose(np.stack(executed), want, atol=1e-5)


class NamedObservationPolicy:
    """A stand-in for an image policy: reads {"state": [2, 3] float32, "cam": [2, 4, 4, 3] uint8} and answers a
    chunk [5, 2] computed from both (so that a mixed-up key or row shows)."""

    observation_spec = {"state": ((2, 3), "float32"), "cam": ((2, 4, 4, 3), "uint8")}
    observation_shape = {"state": (2, 3), "cam": (2, 4, 4, 3)}
    action_shape = (5, 2)

    def act(self, observation, *, deterministic=None, num_samples=None):
        state, cam = observation["state"], observation["cam"]
        assert state.dtype == np.float32 and cam.dtype == np.uint8
        base = state.reshape(len(state), -1).sum(1) + cam.reshape(len(cam), -1).astype(np.float32).mean(1)
        return (base[:, None, None] + np.arange(5)[None, :, None] * np.array([1.0, -1.0])).astype(np.float32)


def test_named_observations_of_an_image_policy():
    policy = NamedObservationPolicy()
    rng = np.random.default_rng(5)

    def observation(batch=()):
        return {"state": rng.normal(size=(*batch, 2, 3)).astype(np.float32),
                "cam": rng.integers(0, 256, size=(*batch, 2, 4, 4, 3), dtype=np.uint8)}

    def want(obs):
        return policy.act({k: v if v.ndim > len(policy.observation_shape[k]) else v[None] for k, v in obs.items()})

    with PolicyServer(policy, port=0, log_every_s=0, max_batch=8) as server:
        with PolicyClient(LOOPBACK, server.port) as client:
            assert client.metadata["observation"] == {"keys": {"state": {"shape": [2, 3], "dtype": "float32"},
                                                               "cam": {"shape": [2, 4, 4, 3], "dtype": "uint8"}}}
            assert client.metadata["action"]["chunk_horizon"] == 5
            one = observation()
            np.testing.assert_allclose(client.infer({"observation": one})["action"], want(one)[0], rtol=1e-6)
            batch = observation((3,))
            np.testing.assert_allclose(client.infer({"observation": batch})["action"], want(batch), rtol=1e-6)
            queue = ActionQueue(client, action_steps=2)
            assert queue(one).shape == (2,) and queue.num_queries == 1
            for bad, code in [({"state": one["state"]}, "bad_request"),  # a camera missing
                              ({**one, "extra": one["state"]}, "bad_request"),
                              ({**one, "cam": one["cam"].astype(np.float32)}, "bad_dtype"),  # images are uint8
                              ({**one, "state": batch["state"]}, "bad_shape"),  # batched state, unbatched image
                              ({**one, "state": np.full((2, 3), np.nan, np.float32)}, "non_finite")]:
                with pytest.raises(PolicyServerError) as info:
                    client.infer({"observation": bad})
                assert info.value.code == code, (bad.keys(), info.value)
            with pytest.raises(PolicyServerError, match="named observations"):
                client.infer({"observation": one["state"]})


def test_serving_guide_examples_run(tmp_path, monkeypatch):
    """The python blocks of docs/serving.md that need no robot (export, and the in-process server) run as written."""
    import re

    blocks = re.findall(r"```python\n(.*?)```", (REPO / "docs" / "serving.md").read_text(), flags=re.S)
    runnable = [block for block in blocks if "env_reset" not in block]  # the robot loop needs a robot
    assert len(runnable) == 2
    monkeypatch.chdir(tmp_path)
    namespace = {}
    for block in runnable:
        exec(compile(block, "docs/serving.md", "exec"), namespace)  # noqa: S102 - the repository's own docs
    assert namespace["queue"].num_queries == 2
