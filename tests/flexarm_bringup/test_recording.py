"""The recorder (``recorder`` executable, :class:`flexarm_bringup.recording.BagRecorder`).

Integration tests: a recorder process records the four flexarm_interfaces topics from a real
publisher process (tests/_recording_peer.py) at 1 kHz; every message must be in the bag
(sequence numbers compared), the bag must be a well-formed rosbag2 bag (MCAP checked with the
``mcap`` library, sqlite3 with ``sqlite3``; both read back and decoded with rosbags), and a
SIGINT or SIGTERM must leave a closed bag holding every message received before the signal.
"""

from __future__ import annotations

import json
import shutil
import signal
import sqlite3
import sys
import time
from pathlib import Path

import pytest
import yaml

from flexarm_bringup.bag_types import find_interface_file

TESTS = Path(__file__).resolve().parents[1]
PEER = TESTS / "_recording_peer.py"
TOPICS = ("/tip_measurement", "/joint_command", "/plant_state", "/observer_state")
#: What rosbag2 stores: $ROS_DISTRO; the wheels do not set it and are Kilted builds.
EXPECTED_DISTRO = __import__("os").environ.get("ROS_DISTRO") or "kilted"
TYPES = {
    "/tip_measurement": "flexarm_interfaces/msg/TipMeasurement",
    "/joint_command": "flexarm_interfaces/msg/JointCommand",
    "/plant_state": "flexarm_interfaces/msg/PlantState",
    "/observer_state": "flexarm_interfaces/msg/ObserverState",
}


def recorder_argv() -> tuple[list[str], bool]:
    """(argv, python): the installed ``recorder`` executable, else ``python -m``."""
    path = shutil.which("recorder")
    if path:
        return [path], False
    return ["-m", "flexarm_bringup.recorder"], True


def start_recorder(spawn, bag: Path, *extra: str):
    argv, python = recorder_argv()
    ready = bag.parent / f"{bag.name}.ready.json"
    report = bag.parent / f"{bag.name}.report.json"
    child = spawn([*argv, "--output", str(bag), "--ready-file", str(ready),
                   "--report", str(report), *extra], python=python, name="recorder")
    return child, ready, report


def wait_for(predicate, timeout: float, what: str, child=None) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        if child is not None and child.poll() is not None:
            pytest.fail(f"{what}: process exited with {child.poll()}:\n{child.output()}")
        time.sleep(0.05)
    pytest.fail(f"timed out waiting for {what}" + (f":\n{child.output()}" if child else ""))


def read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def bag_sequences(bag: Path) -> dict[str, list[int]]:
    """Every message of the bag decoded with rosbags: {topic: [sequence, ...]} (and all others)."""
    from rosbags.highlevel import AnyReader

    out: dict[str, list[int]] = {}
    with AnyReader([bag]) as reader:
        for connection, _stamp, raw in reader.messages():
            msg = reader.deserialize(raw, connection.msgtype)
            out.setdefault(connection.topic, []).append(
                int(msg.sequence) if hasattr(msg, "sequence") else -1)
    return out


def check_mcap(path: Path, expected_counts: dict[str, int]) -> None:
    from mcap.reader import make_reader

    from flexarm_bringup.recording import MCAP_LIBRARY

    with path.open("rb") as handle:
        reader = make_reader(handle)
        header = reader.get_header()
        assert header.profile == "ros2"
        assert header.library == MCAP_LIBRARY
        summary = reader.get_summary()
        assert summary is not None, "MCAP without a summary section (not closed?)"
        schemas = {s.id: s for s in summary.schemas.values()}
        for schema in schemas.values():
            assert schema.encoding == "ros2msg"
            assert schema.data, f"empty message definition for {schema.name}"
        channels = {c.topic: c for c in summary.channels.values()}
        for topic, msgtype in TYPES.items():
            channel = channels[topic]
            assert channel.message_encoding == "cdr"
            assert schemas[channel.schema_id].name == msgtype
            profiles = yaml.safe_load(channel.metadata["offered_qos_profiles"])
            assert isinstance(profiles, list) and profiles
            assert profiles[0]["reliability"] in ("reliable", "best_effort")
            # the type hash rosidl generated, as rosbag2's MCAP plugin stores it per channel
            assert channel.metadata["topic_type_hash"] == installed_hash(msgtype), topic
        counts = summary.statistics.channel_message_counts
        for topic, count in expected_counts.items():
            assert counts[channels[topic].id] == count
        records = [m for m in reader.iter_metadata() if m.name == "rosbag2"]
        assert records, "no rosbag2 metadata record"
        serialized = yaml.safe_load(records[-1].metadata["serialized_metadata"])
        assert serialized["ros_distro"] == EXPECTED_DISTRO
        assert serialized["message_count"] == summary.statistics.message_count
        # every message record is readable by the mcap library too
        seen = sum(1 for _ in reader.iter_messages())
        assert seen == summary.statistics.message_count


def check_sqlite3(path: Path, expected_counts: dict[str, int]) -> None:
    connection = sqlite3.connect(path)
    try:
        tables = {row[0] for row in connection.execute(
            "SELECT name FROM sqlite_master WHERE type='table'")}
        assert {"topics", "messages", "metadata", "message_definitions"} <= tables
        topics = {name: (tid, ty, fmt, qos) for tid, name, ty, fmt, qos in connection.execute(
            "SELECT id, name, type, serialization_format, offered_qos_profiles FROM topics")}
        for topic, msgtype in TYPES.items():
            tid, ty, fmt, qos = topics[topic]
            assert ty == msgtype and fmt == "cdr"
            assert yaml.safe_load(qos)
            (count,) = connection.execute(
                "SELECT COUNT(*) FROM messages WHERE topic_id = ?", (tid,)).fetchone()
            assert count == expected_counts[topic]
        definitions = dict(connection.execute(
            "SELECT topic_type, encoding FROM message_definitions"))
        for msgtype in TYPES.values():
            assert definitions[msgtype] == "ros2msg"
        (distro,) = connection.execute("SELECT ros_distro FROM schema").fetchone()
        assert distro == EXPECTED_DISTRO
        (stored,) = connection.execute("SELECT metadata FROM metadata").fetchone()
        assert yaml.safe_load(stored)["ros_distro"] == EXPECTED_DISTRO
    finally:
        connection.close()


def installed_hash(msgtype: str) -> str:
    """The RIHS01 hash rosidl generated for an installed interface (what rclpy announces)."""
    description = json.loads(find_interface_file(msgtype).with_suffix(".json").read_text())
    return description["type_hashes"][0]["hash_string"]


def check_metadata(bag: Path, storage: str, expected_counts: dict[str, int]) -> None:
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["version"] == 9
    assert meta["ros_distro"] == EXPECTED_DISTRO
    # rosbag2 reads custom_data as a map: never null
    assert isinstance(meta["custom_data"], dict) and meta["custom_data"]
    assert meta["storage_identifier"] == storage
    files = meta["relative_file_paths"]
    assert len(files) == 1 and (bag / files[0]).is_file()
    by_topic = {t["topic_metadata"]["name"]: t for t in meta["topics_with_message_count"]}
    for topic, count in expected_counts.items():
        entry = by_topic[topic]
        assert entry["message_count"] == count
        assert entry["topic_metadata"]["type"] == TYPES[topic]
        assert entry["topic_metadata"]["type_description_hash"].startswith("RIHS01_")
        assert entry["topic_metadata"]["offered_qos_profiles"]


@pytest.mark.integration
@pytest.mark.parametrize(
    ("storage", "qos"), [("mcap", "best_effort"), ("sqlite3", "reliable")])
def test_recorder_records_every_message(spawn, tmp_path, storage, qos):
    """1 kHz x 4 topics for 3 s from another process: every sequence number is in the bag."""
    bag = tmp_path / "bag"
    recorder, ready, report_file = start_recorder(
        spawn, bag, "--storage", storage, "--topics", *TOPICS, "/parameter_events", "/rosout")
    out = tmp_path / "published.json"
    peer = spawn([str(PEER), "--rate", "1000", "--duration", "3", "--qos", qos,
                  "--out", str(out), "--lifetime", "60"], name="peer")
    assert peer.wait(timeout=60) == 0, peer.output()
    published = read_json(out)["published"]
    assert all(n >= 2500 for n in published.values()), published  # the peer kept ~1 kHz
    time.sleep(0.5)
    assert recorder.stop() == 0, recorder.output()

    report = read_json(report_file)
    assert report is not None, recorder.output()
    sequences = bag_sequences(bag)
    for topic in TOPICS:
        assert sorted(sequences[topic]) == list(range(published[topic])), topic
        assert report["topics"][topic]["recorded"] == published[topic]
        assert report["topics"][topic]["first_sequence"] == 0
        assert report["topics"][topic]["last_sequence"] == published[topic] - 1
        assert report["topics"][topic]["reliability"] == qos.upper()
    counts = {t: published[t] for t in TOPICS}
    check_metadata(bag, storage, counts)
    if storage == "mcap":
        check_mcap(bag / "bag.mcap", counts)
    else:
        check_sqlite3(bag / "bag.db3", counts)
    # the stored type hashes are those rosidl generated for the installed interfaces (what
    # rclpy announces on the graph and ros2 bag checks)
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    hashes = {t["topic_metadata"]["name"]: t["topic_metadata"]["type_description_hash"]
              for t in meta["topics_with_message_count"]}
    for topic, msgtype in TYPES.items():
        assert hashes[topic] == installed_hash(msgtype), topic
    assert "Traceback" not in recorder.output()


@pytest.mark.integration
@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_signal_leaves_a_complete_bag(spawn, tmp_path, signum):
    """Signal the recorder mid-stream: the bag opens and holds every message received."""
    bag = tmp_path / "bag"
    recorder, ready, report_file = start_recorder(
        spawn, bag, "--topics", *TOPICS,
        # subscribed at once (known types), so the peer can start right away
        "--qos", *(f"{t}=best_effort" for t in TOPICS))
    wait_for(lambda: (read_json(ready) or {}).get("subscribed") == list(TOPICS), 30,
             "the recorder's subscriptions", recorder)
    out = tmp_path / "published.json"
    peer = spawn([str(PEER), "--rate", "1000", "--duration", "30", "--out", str(out),
                  "--progress-every", "50", "--lifetime", "60"], name="peer")
    wait_for(lambda: min((read_json(out) or {}).get("published", {"x": 0}).values()) >= 1500,
             30, "1.5 s of publishing", peer)
    recorder.proc.send_signal(signum)
    assert recorder.wait(timeout=20) == 0, recorder.output()
    at_signal = read_json(out)["published"]
    assert peer.poll() is None, "the peer must still be publishing when the recorder stops"
    peer.stop()

    report = read_json(report_file)
    assert report is not None and report["closed"], recorder.output()
    assert (bag / "metadata.yaml").is_file()
    sequences = bag_sequences(bag)
    for topic in TOPICS:
        got = sorted(sequences[topic])
        n = report["topics"][topic]["recorded"]
        # every message received before the signal is in the bag, in order, nothing missing
        assert len(got) == n > 1000
        assert got == list(range(n)), topic
        assert n <= at_signal[topic] + 100  # and the recording stopped at the signal
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["message_count"] == report["total_recorded"]
    check_mcap(bag / "bag.mcap", {t: report["topics"][t]["recorded"] for t in TOPICS})
    assert "Traceback" not in recorder.output()


def test_recorder_refuses_an_existing_bag_directory(tmp_path, ros_env):
    import subprocess

    argv, python = recorder_argv()
    existing = tmp_path / "bag"
    existing.mkdir()
    proc = subprocess.run([*([sys.executable] if python else []), *argv, "--output",
                           str(existing)], env=ros_env, capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 2
    assert "exists already" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_recorder_refuses_a_bad_priority(tmp_path, ros_env):
    import subprocess

    argv, python = recorder_argv()
    proc = subprocess.run([*([sys.executable] if python else []), *argv, "--output",
                           str(tmp_path / "bag"), "--priority", "150"], env=ros_env,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert "--priority must be in 0..99" in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "bag").exists()


def test_qos_override_parsing():
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    from flexarm_bringup.recording import RecorderError, apply_override, parse_qos_override

    override = parse_qos_override("reliable,transient_local,depth=50")
    qos = apply_override(QoSProfile(depth=10), override)
    assert qos.reliability == ReliabilityPolicy.RELIABLE
    assert qos.durability == DurabilityPolicy.TRANSIENT_LOCAL
    assert qos.depth == 50
    assert parse_qos_override({"reliability": "best_effort"}) == {
        "reliability": ReliabilityPolicy.BEST_EFFORT}
    with pytest.raises(RecorderError):
        parse_qos_override("sometimes")


def test_adapted_qos_follows_the_publishers():
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    from flexarm_bringup.recording import adapted_qos, to_bag_qos

    reliable = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.TRANSIENT_LOCAL)
    best_effort = QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT)
    assert adapted_qos([reliable]).reliability == ReliabilityPolicy.RELIABLE
    assert adapted_qos([reliable]).durability == DurabilityPolicy.TRANSIENT_LOCAL
    mixed = adapted_qos([reliable, best_effort], depth=123)
    assert mixed.reliability == ReliabilityPolicy.BEST_EFFORT
    assert mixed.durability == DurabilityPolicy.VOLATILE
    assert mixed.depth == 123
    stored = to_bag_qos(reliable)
    assert stored.reliability.name == "RELIABLE" and stored.durability.name == "TRANSIENT_LOCAL"


# -- through the runner: flexarm run --record ---------------------------------------------------


def flexarm_argv() -> list[str]:
    path = shutil.which("flexarm")
    return [path] if path else [sys.executable, "-m", "flexarm_bringup.cli"]


def processes_of(work_dir: Path) -> list[int]:
    """PIDs of the processes a run started (their command lines name its own work dir)."""
    import os

    pids = []
    needle = str(work_dir) + "/"
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        if needle in cmdline or cmdline.rstrip().endswith(str(work_dir)):
            pids.append(int(entry.name))
    return pids


def stop_leftovers(work_dir: Path) -> list[int]:
    import os

    left = processes_of(work_dir)
    for sig in (signal.SIGINT, signal.SIGKILL):
        pids = processes_of(work_dir)
        if not pids:
            break
        for pid in pids:
            try:
                os.kill(pid, sig)
            except ProcessLookupError:
                pass
        deadline = time.monotonic() + 5.0
        while processes_of(work_dir) and time.monotonic() < deadline:
            time.sleep(0.1)
    return left


def count_bag(bag: Path) -> tuple[dict[str, int], dict[str, list[int]]]:
    sequences = bag_sequences(bag)
    return {t: len(v) for t, v in sequences.items()}, sequences


SOAK_S = float(__import__("os").environ.get("FLEXARM_RECORD_SOAK_S", "60"))
# as in test_graph: SCHED_FIFO (plant, observer; the recorder one below) where allowed
SOAK_PRIORITY = ["--priority", "20"] if __import__("os").geteuid() == 0 else []


@pytest.mark.integration
@pytest.mark.slow
def test_realtime_run_records_every_control_message(tmp_path, ros_env):
    """``flexarm run`` realtime at Δt = 1 ms for 60 s with --record: 0 control messages lost."""
    pytest.importorskip("flexarm_bringup.graph")
    bag, work = tmp_path / "bag", tmp_path / "work"
    drops_before = udp_receive_buffer_errors()
    try:
        run = subprocess_run([*flexarm_argv(), "run", "--case", "fig8", "--dt", "0.001",
                              "--mode", "realtime", "--duration", f"{SOAK_S:g}", "--record",
                              str(bag), "--work-dir", str(work), "--json", *SOAK_PRIORITY],
                             ros_env,
                             timeout=SOAK_S * 3 + 120)
    finally:
        stop_leftovers(work)
    # a VM stall longer than the plant's watchdog (>= 50 ms) makes it brake and stop: the run
    # says so (exit 4) and the bag must still hold every message that was published
    braked = run.returncode == 4 and "plant fault: watchdog" in run.stderr
    assert run.returncode == 0 or braked, run.stderr[-3000:]
    result = json.loads(run.stdout)
    nodes = result["nodes"]
    published = {"/tip_measurement": nodes["plant"]["measurements"],
                 "/joint_command": nodes["observer"]["samples"]}
    report = nodes["recorder"]
    counts, sequences = count_bag(bag)
    # (on failure: datagrams the kernel dropped meanwhile, on any socket of the machine)
    drops = udp_receive_buffer_errors() - drops_before
    for topic, n in published.items():
        assert report["topics"][topic]["recorded"] == n, (topic, report["topics"][topic], n,
                                                          f"UdpRcvbufErrors +{drops}")
        assert sorted(sequences[topic]) == list(range(n)), topic
        assert counts[topic] == n
    plant_time = nodes["plant"]["plant_time_s"]
    if braked:
        assert result["fault"] == "plant fault" and nodes["plant"]["status"] == "fault"
        print(f"\nrealtime 1 ms: the plant braked at {plant_time:.3f} s "
              f"({result['fault_detail']}); published {published}, all recorded")
        return
    # the claim is about a whole run: one that stopped early (diverged) proves too little
    assert plant_time >= SOAK_S - 0.01 and not result["diverged"], (plant_time, result)
    assert min(published.values()) >= SOAK_S * 1000 * 0.99, published
    print(f"\nrealtime 1 ms: plant time {plant_time:.3f} s, diverged {result['diverged']}, "
          f"published {published}, recorder cpu {report['cpu_s']:.2f} s in "
          f"{report['duration_s']:.1f} s")


def udp_receive_buffer_errors() -> int:
    """The kernel's count of UDP datagrams dropped for a full receive buffer (all sockets)."""
    lines = Path("/proc/net/snmp").read_text().splitlines()
    names, values = (line.split() for line in lines if line.startswith("Udp:"))
    return int(dict(zip(names, values, strict=True)).get("RcvbufErrors", 0))


def subprocess_run(argv, env, timeout):
    import subprocess

    return subprocess.run(argv, env=env, capture_output=True, text=True, timeout=timeout)


@pytest.mark.integration
@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_signal_on_flexarm_run_leaves_a_complete_bag(tmp_path, ros_env, signum):
    import subprocess

    pytest.importorskip("flexarm_bringup.graph")
    bag, work = tmp_path / "bag", tmp_path / "work"
    log = open(tmp_path / "run.log", "wb")  # noqa: SIM115 - closed below
    proc = subprocess.Popen(
        [*flexarm_argv(), "run", "--case", "fig8", "--dt", "0.004", "--mode", "realtime",
         "--duration", "60", "--record", str(bag), "--work-dir", str(work), "--json",
         *SOAK_PRIORITY],
        env=ros_env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        ready = work / "recorder-ready.json"
        wait_for(lambda: "/plant_state" in (read_json(ready) or {}).get("subscribed", []), 60,
                 "the run's recorder")
        time.sleep(5.0)
        proc.send_signal(signum)
        rc = proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
        left = stop_leftovers(work)
        log.close()
    output = (tmp_path / "run.log").read_text(errors="replace")
    assert not left, f"processes left running after {signum.name}: {left}\n{output[-2000:]}"
    # 4: a VM stall beyond the plant's watchdog braked the arm before the signal came
    assert rc in (0, 1, 130) or (rc == 4 and "plant fault: watchdog" in output), output[-3000:]
    assert (bag / "metadata.yaml").is_file(), output[-3000:]
    report = read_json(work / "recorder-report.json")
    counts, sequences = count_bag(bag)
    for topic in TOPICS:
        assert counts[topic] == report["topics"][topic]["recorded"], topic
        assert counts[topic] > 0, topic
    for topic in ("/plant_state", "/observer_state"):  # reliable: nothing missing in between
        # (an observer that held through a stall publishes its HOLD state with the sequence of
        # its next sample: a repeated number, not a lost one)
        got = sorted(set(sequences[topic]))
        assert got == list(range(got[0], got[0] + len(got))), topic


def test_leftover_finder_finds_a_runs_processes(tmp_path):
    """The clean-up of the runner tests finds (and stops) what names the run's work dir."""
    import subprocess

    work = tmp_path / "work"
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)",
                              str(work / "overrides.yaml")])
    try:
        wait_for(lambda: child.pid in processes_of(work), 10, "the child in /proc")
        assert stop_leftovers(work) == [child.pid]
        assert child.wait(timeout=10) != 0
    finally:
        if child.poll() is None:
            child.kill()


# -- two decoders, and a killed recorder -------------------------------------------------------


def decode_with_mcap_ros2(path: Path) -> dict[str, int]:
    """Every message decoded by Foxglove's mcap-ros2-support (its own CDR and msg parser)."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    counts: dict[str, int] = {}
    with path.open("rb") as handle:
        reader = make_reader(handle, decoder_factories=[DecoderFactory()])
        for _schema, channel, _message, decoded in reader.iter_decoded_messages():
            assert decoded is not None
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
    return counts


def decode_with_rosbags(bag: Path) -> dict[str, int]:
    from rosbags.highlevel import AnyReader

    counts: dict[str, int] = {}
    with AnyReader([bag]) as reader:
        for connection, _stamp, raw in reader.messages():
            reader.deserialize(raw, connection.msgtype)
            counts[connection.topic] = counts.get(connection.topic, 0) + 1
    return counts


def metadata_counts(bag: Path) -> dict[str, int]:
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    counts = {t["topic_metadata"]["name"]: t["message_count"]
              for t in meta["topics_with_message_count"]}
    assert sum(counts.values()) == meta["message_count"]
    return {t: n for t, n in counts.items() if n}


def lockstep_run(ros_env, tmp_path: Path, bag: Path, duration: float = 2.0, extra=()):
    work = tmp_path / "work"
    try:
        run = subprocess_run([*flexarm_argv(), "run", "--case", "fig8", "--dt", "0.004",
                              "--mode", "lockstep", "--duration", f"{duration:g}",
                              "--record", str(bag), "--work-dir", str(work), "--json", *extra],
                             ros_env, timeout=180)
    finally:
        stop_leftovers(work)
    assert run.returncode == 0, run.stderr[-3000:]
    return json.loads(run.stdout)


@pytest.mark.integration
def test_lockstep_bag_decodes_with_two_decoders(tmp_path, ros_env):
    """A lockstep run's bag: every message decodes with mcap-ros2-support and with rosbags, the
    counts equal metadata.yaml, and the standard topics (mirrors included) are in it."""
    pytest.importorskip("mcap_ros2")
    bag = tmp_path / "bag"
    result = lockstep_run(ros_env, tmp_path, bag)
    expected = metadata_counts(bag)
    assert decode_with_mcap_ros2(bag / "bag.mcap") == expected
    assert decode_with_rosbags(bag) == expected
    for topic in ("/tip_measurement", "/joint_command", "/plant_state", "/observer_state",
                  "/joint_states", "/tip_point", "/arm_markers"):
        assert expected.get(topic, 0) > 0, (topic, expected)
    assert expected["/tip_measurement"] == result["nodes"]["plant"]["measurements"]
    check_mcap(bag / "bag.mcap", {})


@pytest.mark.integration
def test_analyze_reindexes_a_killed_recorders_bag(tmp_path, ros_env, spawn):
    """A second recorder on a lockstep run, killed with SIGKILL after the run: no metadata.yaml.
    ``flexarm analyze`` rebuilds it, and the result equals the analysis of the run's own bag."""
    killed = tmp_path / "killed"
    # subscribed at once (known types, reliable as the lockstep publishers); the plant waits
    # until this recorder's readers are matched too: plant_state (min_state_subscribers 3: the
    # runner's Monitor, the run's recorder, this one) and tip_measurement (3: the observer,
    # the run's recorder, this one)
    recorder, ready, _report = start_recorder(
        spawn, killed, "--topics", *TOPICS, "--qos", *(f"{t}=reliable" for t in TOPICS))
    wait_for(lambda: (read_json(ready) or {}).get("subscribed") == list(TOPICS), 30,
             "the recorder's subscriptions", recorder)
    own = tmp_path / "own"
    lockstep_run(ros_env, tmp_path, own, extra=("--domain-id", ros_env["ROS_DOMAIN_ID"],
                                                "--param", "plant.min_state_subscribers=3",
                                                "--param", "plant.min_tip_subscribers=3"))
    time.sleep(2.5)  # past the recorder's next chunk flush (every second)
    recorder.proc.send_signal(signal.SIGKILL)
    recorder.wait(timeout=10)
    assert not (killed / "metadata.yaml").exists()
    assert (killed / "killed.mcap").is_file()

    def analyze(bag: Path) -> dict:
        run = subprocess_run([*flexarm_argv(), "analyze", str(bag), "--case", "fig8", "--json"],
                             ros_env, timeout=120)
        assert run.returncode == 0, run.stderr[-3000:]
        return json.loads(run.stdout)

    recovered = analyze(killed)
    assert (killed / "metadata.yaml").is_file()
    reference = analyze(own)
    counts = metadata_counts(killed)
    own_counts = metadata_counts(own)
    # the per-sample topics of a lockstep run are the same in both bags (plant_state also goes
    # out at a wall-clock rate while the plant waits or holds: its count depends on timing)
    for topic in ("/tip_measurement", "/joint_command", "/observer_state"):
        assert counts[topic] == own_counts[topic], topic
    states = sorted(bag_sequences(killed)["/plant_state"])
    assert states == list(range(states[0], states[0] + len(states)))
    assert decode_with_mcap_ros2(killed / "killed.mcap") == counts
    for key in ("final_state", "settling_time_s", "converged"):
        if key in reference:
            assert recovered[key] == reference[key], key


def test_reindex_stops_at_a_cut_off_record(tmp_path):
    """A file cut in the middle of a chunk: what precedes the cut is recovered, in order."""
    from flexarm_bringup.bag_types import make_typestore, message_definition
    from flexarm_bringup.recording import McapBagWriter, reindex

    typestore = make_typestore()
    msgtype = TYPES["/tip_measurement"]
    msgdef, digest = message_definition(typestore, msgtype)
    types = typestore.types
    bag = tmp_path / "bag"
    writer = McapBagWriter(bag)
    writer.set_custom_data("case", "fig8")
    writer.open()
    connection = writer.add_connection("/tip_measurement", msgtype, msgdef=msgdef, rihs01=digest)
    for i in range(3000):
        msg = types[msgtype](
            header=types["std_msgs/msg/Header"](
                stamp=types["builtin_interfaces/msg/Time"](sec=1, nanosec=i), frame_id="world"),
            sequence=i, tip_position=types["geometry_msgs/msg/Point"](x=1.0, y=0.0, z=0.5))
        writer.write(connection, 10**9 + i * 10**6, typestore.serialize_cdr(msg, msgtype))
        if i % 1000 == 999:
            writer.flush()  # three complete chunks
    writer.write(connection, 10**9 + 3000 * 10**6, b"\0" * 64)
    writer._stream.flush()
    data = (bag / "bag.mcap").read_bytes()
    (bag / "bag.mcap").write_bytes(data[:-7])  # the writer died in the middle of a record
    result = reindex(bag)
    assert result["topics"] == {"/tip_measurement": 3000}
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["custom_data"]["case"] == "fig8"
    assert meta["ros_distro"] == EXPECTED_DISTRO
    assert sorted(bag_sequences(bag)["/tip_measurement"]) == list(range(3000))
    check_mcap_file = decode_with_mcap_ros2(bag / "bag.mcap")
    assert check_mcap_file == {"/tip_measurement": 3000}
