"""The client against a server with TLS, client certificates and tokens,
made by ``docker/make-certs.sh`` (the recipe docker/README.md gives); and a
``grpcio`` client generated from the proto alone, in a fresh interpreter."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import grpc
import pytest
from conftest import REPO_ROOT, ServerProcess, free_port

import freepush
from freepush import FreepushError

MAKE_CERTS = REPO_ROOT / "docker" / "make-certs.sh"
#: Box centre when the robot at the origin, facing +x, touches its face.
CONTACT_X = 0.386 / 2 + 0.27
GOAL = (CONTACT_X + 1.0, 0.0)
#: A budget no loaded test machine misses: these tests are about access.
CONFIG = {"mpc": {"deadline_ms": 2000.0}}


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("pki")
    subprocess.run(["bash", str(MAKE_CERTS), str(out)], check=True, capture_output=True)
    return out


def secure_flags(pki: Path) -> tuple[str, ...]:
    return (
        "--tls-cert", str(pki / "server.pem"),
        "--tls-key", str(pki / "server.key"),
        "--tls-client-ca", str(pki / "ca.pem"),
        "--auth-token-file", str(pki / "tokens"),
    )  # fmt: skip


@pytest.fixture(scope="module")
def secure_server(
    server_bin: Path, pki: Path, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[ServerProcess]:
    flags = secure_flags(pki)
    proc = ServerProcess(server_bin, tmp_path_factory.mktemp("secure"), extra_args=flags)
    proc.start()
    yield proc
    proc.stop()


def https(server: ServerProcess) -> str:
    return "https://localhost:" + server.address.rsplit(":", 1)[1]


def token(pki: Path) -> str:
    return (pki / "client-token").read_text().strip()


def start_observation(seq: int) -> freepush.pb.Observation:
    return freepush.observation(seq, 0.1 * seq, (0.0, 0.0, 0.0), 0.0, 0.0, (CONTACT_X, 0.0, 0.0))


def test_tls_with_a_token_runs_a_session(secure_server: ServerProcess, pki: Path) -> None:
    with freepush.connect(
        https(secure_server),
        timeout=10.0,
        ca=pki / "ca.pem",
        cert=pki / "client.pem",
        key=(pki / "client.key").read_bytes(),
        token=token(pki),
    ) as client:
        assert client.health() == "SERVING"
        with client.session(CONFIG, goal=GOAL, session_name="tls") as session:
            for seq in range(2):
                reply = session.step(start_observation(seq))
                assert math.isfinite(reply.v) and math.isfinite(reply.omega)
            # Shown with the name of its token (make-certs.sh names it robot).
            stats = client.stats()
            assert [(s.name, s.caller) for s in stats.sessions] == [("tls", "robot")]


def test_a_session_reconnects_with_its_tls_and_token(
    server_bin: Path, pki: Path, tmp_path: Path
) -> None:
    proc = ServerProcess(
        server_bin, tmp_path, listen=f"127.0.0.1:{free_port()}", extra_args=secure_flags(pki)
    )
    try:
        port = proc.start().rsplit(":", 1)[1]
        with freepush.connect(
            f"localhost:{port}",  # TLS because of the options
            timeout=10.0,
            retries=5,
            ca=pki / "ca.pem",
            cert=pki / "client.pem",
            key=pki / "client.key",
            token=token(pki),
        ) as client:
            with client.session(CONFIG, goal=GOAL, reply_timeout=60.0) as session:
                session.step(start_observation(0))
                proc.kill()
                proc.start()
                reply = session.step(start_observation(1))
                assert reply.seq == 1 and session.reconnects == 1
                assert [s.caller for s in client.stats().sessions] == ["robot"]
    finally:
        proc.kill()


def test_without_the_token_every_call_but_health_is_unauthenticated(
    secure_server: ServerProcess, pki: Path
) -> None:
    for bad in (None, "not-the-token-of-this-server-42"):
        with freepush.connect(
            https(secure_server),
            timeout=10.0,
            ca=pki / "ca.pem",
            cert=pki / "client.pem",
            key=pki / "client.key",
            token=bad,
        ) as client:
            calls = {
                "Plan": lambda c=client: c.plan(CONFIG, [0.0] * 9, GOAL),
                "Simulate": lambda c=client: c.simulate(None, [0.0] * 9, [(0.1, 0.0)], 0.1),
                "GetStats": lambda c=client: c.stats(),
            }
            for name, call in calls.items():
                with pytest.raises(FreepushError) as e:
                    call()
                assert e.value.code == grpc.StatusCode.UNAUTHENTICATED, (bad, name, e.value)
            with pytest.raises(FreepushError) as e:
                with client.session(CONFIG, goal=GOAL) as session:
                    session.step(start_observation(0))
            assert e.value.code == grpc.StatusCode.UNAUTHENTICATED, (bad, "Control", e.value)
            assert client.health() == "SERVING"


def test_without_a_client_certificate_no_connection_is_made(
    secure_server: ServerProcess, pki: Path
) -> None:
    with pytest.raises(FreepushError) as e:
        freepush.connect(https(secure_server), timeout=3.0, ca=pki / "ca.pem", token=token(pki))
    assert e.value.code == grpc.StatusCode.UNAVAILABLE
    with pytest.raises(FreepushError) as e:
        freepush.connect(https(secure_server).replace("https", "http"), timeout=3.0, ca=b"x")
    assert e.value.code == grpc.StatusCode.INVALID_ARGUMENT


#: A client of its own: stubs generated from proto/ into a directory, run in
#: a fresh interpreter that never imports the freepush package.
PROTO_ONLY_CLIENT = r'''
import json, queue, sys
import grpc
import freepush_pb2 as pb
import freepush_pb2_grpc as pb_grpc

address, ca, cert, key, token = sys.argv[1:6]
credentials = grpc.ssl_channel_credentials(
    root_certificates=open(ca, "rb").read(),
    private_key=open(key, "rb").read(),
    certificate_chain=open(cert, "rb").read(),
)
channel = grpc.secure_channel(address, credentials)
stub = pb_grpc.FreePushStub(channel)
auth = [("authorization", "Bearer " + token)]
contact_x = 0.386 / 2 + 0.27
config = pb.Config(mpc=pb.MpcSettings(deadline_ms=2000.0))


def control(metadata):
    """Three observations in lock step: each sent once the last is answered."""
    outbox = queue.Queue()

    def requests():
        while (request := outbox.get()) is not None:
            yield request

    def observe(seq):
        outbox.put(pb.ControlRequest(observation=pb.Observation(
            client_time=0.1 * seq, seq=seq, robot=pb.Pose2D(), object=pb.Pose2D(x=contact_x))))

    outbox.put(pb.ControlRequest(config=pb.SessionConfig(
        config=config, goal=pb.Goal(x=contact_x + 1.0, y=0.0), session_name="proto-only")))
    observe(0)
    replies = []
    for reply in stub.Control(requests(), metadata=metadata, timeout=60):
        replies.append((reply.v, reply.omega))
        if len(replies) == 3:
            outbox.put(None)
        else:
            observe(len(replies))
    return replies


def code(call):
    try:
        call()
        return "OK"
    except grpc.RpcError as e:
        return e.code().name


out = {"control": control(auth)}
state = pb.State(values=[0.0] * 9)
goal = pb.Goal(x=contact_x + 1.0, y=0.0)
out["unauthenticated"] = {
    "Control": code(lambda: control(None)),
    "Plan": code(lambda: stub.Plan(pb.PlanRequest(config=config, state=state, goal=goal))),
    "Simulate": code(lambda: stub.Simulate(pb.SimulateRequest(
        x0=state, controls=[pb.ControlInput(a=0.1, xi=0.0)], dt=0.1))),
    "GetStats": code(lambda: stub.GetStats(pb.StatsRequest())),
}
# grpc.health.v1.Health/Check for "": an empty request; SERVING is field 1 = 1.
check = channel.unary_unary("/grpc.health.v1.Health/Check")
out["health"] = list(check(b"", timeout=10))
print(json.dumps(out))
'''


def test_a_grpcio_client_from_the_proto_alone(
    secure_server: ServerProcess, pki: Path, tmp_path: Path
) -> None:
    from grpc_tools import protoc

    proto_dir = REPO_ROOT / "proto" / "freepush" / "v1"
    rc = protoc.main(
        [
            "grpc_tools.protoc",
            f"--proto_path={proto_dir}",
            f"--python_out={tmp_path}",
            f"--grpc_python_out={tmp_path}",
            "freepush.proto",
        ]
    )
    assert rc == 0
    script = tmp_path / "proto_only_client.py"
    script.write_text(PROTO_ONLY_CLIENT)
    run = subprocess.run(
        [
            sys.executable,
            str(script),  # its directory, with the stubs, first on the path
            f"localhost:{https(secure_server).rsplit(':', 1)[1]}",
            str(pki / "ca.pem"),
            str(pki / "client.pem"),
            str(pki / "client.key"),
            token(pki),
        ],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
    )
    assert run.returncode == 0, run.stderr
    out = json.loads(run.stdout)
    assert len(out["control"]) == 3
    assert all(math.isfinite(v) and math.isfinite(w) for v, w in out["control"])
    assert out["unauthenticated"] == {
        "Control": "UNAUTHENTICATED",
        "Plan": "UNAUTHENTICATED",
        "Simulate": "UNAUTHENTICATED",
        "GetStats": "UNAUTHENTICATED",
    }
    assert out["health"] == [0x08, 0x01]
