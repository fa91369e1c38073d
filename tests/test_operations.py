"""Operating the service as a process: SIGKILL and restart, a full disk, a
read-only folder, closed-by-default sessions. `serve` runs as its console
command does (python -m service.cli) in a subprocess; frames come from a real
replay over loopback Zenoh."""

from __future__ import annotations

import argparse
import resource
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import msgpack
import pytest
import zenoh

from replay.stream.publisher import ReplayPublisher
from replay.stream.scene import ReplayScene, synthetic_scene
from service.decision_log import read_decision_log
from service.zenoh_session import (
    DEFAULT_ENDPOINT,
    add_zenoh_arguments,
    free_port,
    loopback_config,
    zenoh_config,
)

WAIT_S = 60.0


@pytest.fixture(scope="module")
def scene() -> ReplayScene:
    return synthetic_scene("merge", 0.3, seed=11, warmup_s=40.0)


def _serve(models: Path, port: int, *extra: str, limit_file_bytes: int | None = None):
    def limit() -> None:  # in the child: writes past the limit fail with EFBIG, like a full disk
        if limit_file_bytes is not None:
            signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
            resource.setrlimit(resource.RLIMIT_FSIZE, (limit_file_bytes, limit_file_bytes))

    command = [sys.executable, "-m", "service.cli", "serve", "--models", str(models)]
    command += ["--listen", f"tcp/127.0.0.1:{port}", *extra]
    return subprocess.Popen(command, stderr=subprocess.PIPE, text=True, preexec_fn=limit)


@contextmanager
def _replaying(
    port: int, scene: ReplayScene, speed: float = 4.0, whole: bool = False
) -> Iterator[threading.Event]:
    """A replay of the scene into the service on `port` (stopped when the block
    ends, or played to its end with `whole`); the event is set at the first
    prediction received."""
    client = zenoh.open(loopback_config(port, listen=False))
    predicted = threading.Event()
    sub = client.declare_subscriber("hp/*/pred", lambda s: predicted.set())
    stop = threading.Event()
    publisher = ReplayPublisher(client, scene, speed=speed)
    thread = threading.Thread(target=publisher.run, args=(stop, 30.0))
    thread.start()
    try:
        yield predicted
        if whole:
            thread.join()
    finally:
        stop.set()
        thread.join()
        sub.undeclare()
        client.close()


def _stop(serve: subprocess.Popen) -> str:
    serve.send_signal(signal.SIGTERM)
    _, err = serve.communicate(timeout=WAIT_S)
    return err


def test_a_sigkilled_service_restarts_and_keeps_the_crashed_log(
    scene: ReplayScene, service_models_dir: Path, tmp_path: Path
) -> None:
    port, log_path = free_port(), tmp_path / "decisions.msgpack"
    serve = _serve(service_models_dir, port, "--decision-log", str(log_path))
    try:
        with _replaying(port, scene) as predicted:
            assert predicted.wait(WAIT_S), "no prediction before the kill"
            time.sleep(1.5)  # past a flush of the decision log (every second)
            serve.send_signal(signal.SIGKILL)
            serve.wait(WAIT_S)
        serve = _serve(service_models_dir, port, "--decision-log", str(log_path))
        with _replaying(port, scene) as predicted:
            assert predicted.wait(WAIT_S), "no prediction after the restart"
        err = _stop(serve)
    finally:
        if serve.poll() is None:
            serve.kill()
    assert serve.returncode == 0, err
    (crashed,) = tmp_path.glob("decisions.msgpack.crashed-*.part")
    assert "kept the decision log of a run that did not close" in err
    frames = [r for r in read_decision_log(crashed) if r["kind"] == "frame"]
    assert frames, "the crashed run's records were lost"
    records = list(read_decision_log(log_path))
    assert records[-1]["kind"] == "end" and records[-1]["frames"] >= 1


def test_a_full_disk_loses_no_prediction_and_renames_nothing_incomplete(
    scene: ReplayScene, service_models_dir: Path, tmp_path: Path
) -> None:
    port = free_port()
    rrd, log_path = tmp_path / "serve.rrd", tmp_path / "decisions.msgpack"
    serve = _serve(
        service_models_dir,
        port,
        "--rerun-save",
        str(rrd),
        "--decision-log",
        str(log_path),
        limit_file_bytes=150_000,
    )
    try:
        with _replaying(port, scene, speed=6.0, whole=True) as predicted:
            assert predicted.wait(WAIT_S), "no prediction"
        err = _stop(serve)
    finally:
        if serve.poll() is None:
            serve.kill()
    assert serve.returncode == 3, err
    assert "Traceback" not in err and "output incomplete" in err
    assert "decision log: cannot write" in err
    assert not rrd.exists() and not log_path.exists()  # nothing incomplete under a final name
    assert (tmp_path / "decisions.msgpack.part").exists()
    summary = next(line for line in err.splitlines() if "frames in" in line)
    frames_in = int(summary.split("serve: ")[1].split(" frames in")[0])
    predicted_frames = int(summary.split(", ")[1].split(" predicted")[0])
    skipped = int(summary.split(", ")[2].split(" skipped")[0])
    assert frames_in == predicted_frames + skipped > 0  # every frame was served


def test_a_read_only_decision_log_folder_is_one_clear_error(service_models_dir: Path) -> None:
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "service.cli",
            "serve",
            "--models",
            str(service_models_dir),
            "--decision-log",
            "/sys/hybrid-predict-decisions.msgpack",  # /sys is read-only, even for root
            "--listen",
            f"tcp/127.0.0.1:{free_port()}",
        ],
        capture_output=True,
        text=True,
        timeout=WAIT_S,
    )
    assert done.returncode == 2
    assert "Traceback" not in done.stderr
    assert "--decision-log /sys/hybrid-predict-decisions.msgpack: cannot write" in done.stderr


def _config(role: str, *argv: str) -> zenoh.Config:
    parser = argparse.ArgumentParser()
    add_zenoh_arguments(parser, role)  # type: ignore[arg-type]
    return zenoh_config(parser.parse_args(list(argv)))


@pytest.mark.parametrize("role", ["listen", "connect"])
def test_sessions_are_closed_by_default(role: str) -> None:
    config = _config(role)
    assert config.get_json("scouting/multicast/enabled") == "false"
    other = "connect" if role == "listen" else "listen"
    assert config.get_json(f"{role}/endpoints") == f'["{DEFAULT_ENDPOINT}"]'
    assert config.get_json(f"{other}/endpoints") == "[]"


def test_discovery_and_endpoints_open_them_on_request() -> None:
    config = _config("listen", "--discovery", "--connect", "tcp/127.0.0.1:7000")
    assert config.get_json("scouting/multicast/enabled") == "true"
    assert config.get_json("connect/endpoints") == '["tcp/127.0.0.1:7000"]'
    assert config.get_json("listen/endpoints") == "[]"


def _router(endpoint: str) -> subprocess.Popen:
    """`hybrid-predict router` listening on `endpoint`, once it is up."""
    router = subprocess.Popen(
        [sys.executable, "-m", "service.cli", "router", "--listen", endpoint],
        stderr=subprocess.PIPE,
        text=True,
    )
    assert router.stderr is not None and router.stderr.readline().startswith("router: up")
    return router


def _client(endpoint: str) -> zenoh.Session:
    config = zenoh.Config()
    config.insert_json5("mode", '"client"')
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("connect/endpoints", f'["{endpoint}"]')
    return zenoh.open(config)


def test_a_router_restart_is_survived_and_its_lost_frames_are_counted(
    scene: ReplayScene, service_models_dir: Path
) -> None:
    from service.daemon import ServeConfig, Service
    from service.models import load_models

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = _router(endpoint)
    served, fed = _client(endpoint), _client(endpoint)
    service = Service(
        served, load_models(service_models_dir), ServeConfig(instance="routed"), log=None
    ).start()
    received: list[float] = []
    sub = fed.declare_subscriber("hp/*/pred", lambda s: received.append(time.monotonic()))
    stop = threading.Event()
    publisher = ReplayPublisher(fed, scene, speed=1.0)
    thread = threading.Thread(target=publisher.run, args=(stop, 30.0))
    thread.start()
    try:
        deadline = time.monotonic() + WAIT_S
        while len(received) < 10 and time.monotonic() < deadline:
            time.sleep(0.05)
        router.kill()
        router.wait()
        time.sleep(2.0)  # the outage
        router = _router(endpoint)
        back_at = time.monotonic()
        while not [t for t in received if t > back_at] and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(1.0)
    finally:
        stop.set()
        thread.join()
        status = service.stop()
        sub.undeclare()
        served.close()
        fed.close()
        router.kill()
    after = [t for t in received if t > back_at]
    assert after, "no prediction after the router came back"
    assert status["frames_missing"] > 0  # the outage's frames, counted
    assert status["counters"].get("internal_errors", 0) == 0


def _certificates(folder: Path, names: tuple[str, ...]) -> None:
    """A test CA, and a key and certificate signed by it per name (its common
    name; the router's also valid for localhost and 127.0.0.1)."""

    def openssl(*args: str) -> None:
        subprocess.run(["openssl", *args], check=True, capture_output=True, cwd=folder)

    openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key",
            "-out", "ca.pem", "-days", "2", "-subj", "/CN=hybrid-predict test CA")  # fmt: skip
    (folder / "san.ext").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n")
    for name in names:
        openssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{name}.key",
                "-out", f"{name}.csr", "-subj", f"/CN={name}")  # fmt: skip
        openssl("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key",
                "-CAcreateserial", "-out", f"{name}.pem", "-days", "2",
                "-extfile", "san.ext")  # fmt: skip


def _client_config(folder: Path, name: str, endpoint: str) -> str:
    """The README's client recipe: TLS to the router, with this name's certificate."""
    return f"""{{
  mode: "client",
  connect: {{ endpoints: ["{endpoint}"] }},
  scouting: {{ multicast: {{ enabled: false }} }},
  transport: {{ link: {{ tls: {{
    root_ca_certificate: "{folder}/ca.pem",
    enable_mtls: true,
    connect_private_key: "{folder}/{name}.key",
    connect_certificate: "{folder}/{name}.pem",
  }} }} }},
}}"""


def _router_config(folder: Path, endpoint: str, allowed: list[str]) -> str:
    """The README's router recipe: TLS with client certificates (mTLS), and an
    ACL that denies by default and lets the listed certificates' common names
    publish, subscribe, query and answer under hp/**."""
    names = ", ".join(f'"{n}"' for n in allowed)
    return f"""{{
  mode: "router",
  listen: {{ endpoints: ["{endpoint}"] }},
  scouting: {{ multicast: {{ enabled: false }} }},
  transport: {{ link: {{ tls: {{
    root_ca_certificate: "{folder}/ca.pem",
    enable_mtls: true,
    listen_private_key: "{folder}/router.key",
    listen_certificate: "{folder}/router.pem",
  }} }} }},
  access_control: {{
    enabled: true,
    default_permission: "deny",
    rules: [{{
      id: "hp",
      permission: "allow",
      flows: ["ingress", "egress"],
      messages: ["put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
                 "liveliness_token", "declare_liveliness_subscriber", "liveliness_query"],
      key_exprs: ["hp/**"],
    }}],
    subjects: [{{ id: "hybrid-predict", cert_common_names: [{names}] }}],
    policies: [{{ rules: ["hp"], subjects: ["hybrid-predict"] }}],
  }},
}}"""


def test_tls_and_an_acl_let_only_listed_certificates_through(
    scene: ReplayScene, service_models_dir: Path, tmp_path: Path
) -> None:
    _certificates(tmp_path, ("router", "serve", "replay", "intruder"))
    endpoint = f"tls/localhost:{free_port()}"
    router_file = tmp_path / "router.json5"
    router_file.write_text(_router_config(tmp_path, endpoint, ["serve", "replay"]))
    for name in ("serve", "replay", "intruder"):
        (tmp_path / f"{name}.json5").write_text(_client_config(tmp_path, name, endpoint))
    router = subprocess.Popen(  # the router command, with the recipe's file
        [sys.executable, "-m", "service.cli", "router", "--zenoh-config", str(router_file)],
        stderr=subprocess.PIPE,
        text=True,
    )
    serve = None
    try:
        assert router.stderr is not None and router.stderr.readline().startswith("router: up")
        serve = subprocess.Popen(
            [sys.executable, "-m", "service.cli", "serve", "--models", str(service_models_dir),
             "--zenoh-config", str(tmp_path / "serve.json5")],  # fmt: skip
            stderr=subprocess.PIPE,
            text=True,
        )
        fed = zenoh.open(zenoh.Config.from_file(str(tmp_path / "replay.json5")))
        intruder = zenoh.open(zenoh.Config.from_file(str(tmp_path / "intruder.json5")))
        seen_by_intruder = threading.Event()
        spy = intruder.declare_subscriber("hp/*/pred", lambda s: seen_by_intruder.set())
        predicted = threading.Event()
        sub = fed.declare_subscriber("hp/*/pred", lambda s: predicted.set())
        frames_in = [0]
        status_sub = fed.declare_subscriber(
            "hp/status/*",
            lambda s: frames_in.__setitem__(0, msgpack.unpackb(s.payload.to_bytes())["frames_in"]),
        )
        publisher = ReplayPublisher(fed, scene, speed=4.0)
        thread = threading.Thread(target=publisher.run, args=(threading.Event(), 60.0))
        thread.start()
        assert predicted.wait(WAIT_S), "the listed certificates got no prediction through"
        for k in range(50):  # garbage into the served scene from an unlisted certificate
            intruder.put(f"hp/{scene.name}/obs", b"\xc1 forged %d" % k)
        thread.join()
        deadline = time.monotonic() + WAIT_S
        while frames_in[0] < publisher.stats.frames_sent and time.monotonic() < deadline:
            time.sleep(0.1)  # the last frames reach the service
        err = _stop(serve)
        for entity in (sub, spy, status_sub):
            entity.undeclare()
        fed.close()
        intruder.close()
    finally:
        for process in (serve, router):
            if process is not None and process.poll() is None:
                process.kill()
    assert serve.returncode == 0, err
    summary = next(line for line in err.splitlines() if "frames in" in line)
    assert f"serve: {publisher.stats.frames_sent} frames in" in summary
    assert "rejected none" in summary  # none of the intruder's 50 messages arrived
    assert not seen_by_intruder.is_set()
