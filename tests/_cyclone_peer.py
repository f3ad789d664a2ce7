"""An Eclipse Cyclone DDS participant that reads the graph's tip measurements (another vendor).

Subscribes to ``rt/tip_measurement`` (the DDS topic of the ROS 2 topic ``/tip_measurement``)
with IDL types equivalent to ``flexarm_interfaces/msg/TipMeasurement``, declared here in
Python (``cyclonedds.idl``) under the names rosidl gives them on the wire
(``<pkg>::msg::dds_::<Type>_``). Only types without sequences: for a type with a sequence
(``PlantState``) the two vendors could not read each other's XTypes type objects here
(Cyclone: "invalid type object", Fast DDS: "Inconsistent TypeObject") and the failing type
look-ups disturbed the graph's own discovery. Loopback only: the configuration (written by
the test into ``CYCLONEDDS_URI``) names the loopback interface, no multicast, and a peer list.

Writes ``{"ready": bool, "matched": n, "sequences": [...], "received": n}`` to ``--out``
(rewritten every ``--progress-every`` samples and at the end); stops on SIGINT/SIGTERM or
after ``--lifetime`` s.

    CYCLONEDDS_URI=file://cyclone.xml python tests/_cyclone_peer.py --domain 93 --out seen.json
"""


import argparse
import json
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path


def loopback_config(participant_index: str = "none", max_auto_index: int = 9,
                    spdp_interval: str = "0.5s", reorder_max_samples: int = 10000) -> str:
    """A Cyclone DDS configuration that stays on 127.0.0.1 (unicast, peer list).

    With ``ParticipantIndex`` none the participant listens on an ephemeral port that the Fast
    DDS participants cannot guess: they learn it from its SPDP announcements, which go to the
    well-known ports of participant indices 0..``max_auto_index`` on 127.0.0.1 every
    ``spdp_interval`` (Cyclone's default, 30 s, would leave a graph started after this
    participant undiscovered for up to 30 s).

    ``reorder_max_samples`` sets Cyclone's ``Internal/PrimaryReorderMaxSamples`` and
    ``SecondaryReorderMaxSamples`` (default 128 each). A reliable reader that matches a writer
    mid-stream holds what arrives until the writer's next heartbeat puts it in sync; with the
    default, it kept the first 128 samples and dropped the rest up to that heartbeat for good
    (a lockstep stream at about 670 samples/s, Fast DDS's 3 s heartbeat period: 4 of 9 late
    matches lost 171-330 samples, each right after its first 128). With 10,000, 0 of 9 lost any.
    ``0`` keeps Cyclone's defaults."""
    internal = ""
    if reorder_max_samples:
        n = int(reorder_max_samples)
        internal = (f"\n    <Internal><PrimaryReorderMaxSamples>{n}</PrimaryReorderMaxSamples>"
                    f"<SecondaryReorderMaxSamples>{n}</SecondaryReorderMaxSamples></Internal>")
    return f"""<?xml version="1.0" encoding="UTF-8" ?>
<CycloneDDS xmlns="https://cdds.io/config">
  <Domain id="any">
    <General>
      <Interfaces><NetworkInterface address="127.0.0.1"/></Interfaces>
      <AllowMulticast>false</AllowMulticast>
    </General>
    <Discovery>
      <ParticipantIndex>{participant_index}</ParticipantIndex>
      <MaxAutoParticipantIndex>{max_auto_index}</MaxAutoParticipantIndex>
      <Peers><Peer address="127.0.0.1"/></Peers>
      <SPDPInterval>{spdp_interval}</SPDPInterval>
    </Discovery>{internal}
  </Domain>
</CycloneDDS>
"""


from cyclonedds.idl import IdlStruct  # noqa: E402 - after the docstring helpers above
from cyclonedds.idl.types import float64, int32, uint32, uint64  # noqa: E402


@dataclass
class Time(IdlStruct, typename="builtin_interfaces::msg::dds_::Time_"):
    sec: int32
    nanosec: uint32


@dataclass
class Header(IdlStruct, typename="std_msgs::msg::dds_::Header_"):
    stamp: Time
    frame_id: str


@dataclass
class Point(IdlStruct, typename="geometry_msgs::msg::dds_::Point_"):
    x: float64
    y: float64
    z: float64


@dataclass
class TipMeasurement(IdlStruct, typename="flexarm_interfaces::msg::dds_::TipMeasurement_"):
    header: Header
    sequence: uint64
    tip_position: Point


def _write(path: Path, data: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data))
    tmp.replace(path)


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--domain", type=int, required=True)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--topic", default="rt/tip_measurement")
    parser.add_argument("--lifetime", type=float, default=120.0)
    parser.add_argument("--progress-every", type=int, default=200)
    args = parser.parse_args()

    from cyclonedds.core import Policy, Qos
    from cyclonedds.domain import DomainParticipant
    from cyclonedds.sub import DataReader
    from cyclonedds.topic import Topic
    from cyclonedds.util import duration

    stop = {"flag": False}

    def _on_signal(signum, frame):  # noqa: ARG001
        stop["flag"] = True

    signal.signal(signal.SIGINT, _on_signal)
    signal.signal(signal.SIGTERM, _on_signal)

    tip_type = TipMeasurement
    participant = DomainParticipant(args.domain)
    topic = Topic(participant, args.topic, tip_type)
    # the graph's lockstep control QoS: reliable, volatile; keep every sample here
    qos = Qos(Policy.Reliability.Reliable(duration(seconds=1)), Policy.History.KeepAll,
              Policy.Durability.Volatile)
    reader = DataReader(participant, topic, qos=qos)
    sequences: list[int] = []
    last_position = None
    start = time.monotonic()
    _write(args.out, {"ready": True, "matched": 0, "received": 0, "sequences": []})
    while not stop["flag"] and time.monotonic() - start < args.lifetime:
        samples = reader.take(N=1000)
        samples = [x for x in samples if x.sample_info.valid_data]  # not the writers' unregister
        for sample in samples:
            sequences.append(int(sample.sequence))
            last_position = [sample.tip_position.x, sample.tip_position.y,
                             sample.tip_position.z]
        if samples and len(sequences) % args.progress_every < len(samples):
            matched = reader.get_subscription_matched_status().current_count
            _write(args.out, {"ready": True, "matched": matched, "received": len(sequences),
                              "sequences": sequences, "last_position": last_position})
        if not samples:
            time.sleep(0.002)
    matched = reader.get_subscription_matched_status().current_count
    _write(args.out, {"ready": True, "matched": matched, "received": len(sequences),
                      "sequences": sequences, "last_position": last_position, "done": True})
    return 0


if __name__ == "__main__":
    sys.exit(main())
