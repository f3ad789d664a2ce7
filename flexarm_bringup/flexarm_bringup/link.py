"""``link``: a network link between plant and observer, with delay, jitter and loss.

    ros2 run flexarm_bringup link --ros-args -p delay:=0.002 -p jitter:=0.0005 -p loss:=0.01

The relay sits on the two control topics only. The observer is started with its topics remapped
(:func:`observer_remap_args`): it subscribes ``link/tip_measurement`` and publishes
``link/joint_command``; the relay forwards ``tip_measurement`` -> ``link/tip_measurement`` and
``link/joint_command`` -> ``joint_command``. ``plant_state`` and ``observer_ready`` (the start
handshake) do not cross the link. Messages are forwarded as the serialized bytes that arrived, so
every stamp (the plant measures the loop latency from them) is kept bit for bit.

ROS-free core
-------------
:class:`LinkConfig`
    delay (s, the mean one-way delay), jitter (s, the standard deviation of the delay), the
    jitter distribution, loss (fraction of messages dropped), seed.
:class:`LinkModel`
    The fate of one message: dropped, or delivered after a delay. The draw of message
    ``sequence`` on stream ``stream`` comes from its own generator seeded with
    ``(seed, stream, sequence)``, so it does not depend on arrival order or on messages lost
    before the link; an offline twin recomputes every message's fate from the seed.
:class:`DelayLine`
    The queue of messages in flight on an injectable clock: ``push`` on arrival, ``due`` gives
    the messages whose release time has come.

The node (:class:`LinkRelay`) releases messages from a thread of its own that sleeps until the
next release time, so the delay is not rounded to an executor timer's tick.
"""

from __future__ import annotations

import heapq
import itertools
import math
import random
import struct
import sys
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import asdict, dataclass
from typing import Any

#: Jitter distributions; each has mean ``delay`` and standard deviation ``jitter`` before the
#: delay is clipped at 0 (clipping raises the mean when the jitter is not small against the delay).
DISTRIBUTIONS = ("normal", "uniform", "exponential")

#: ``(stream, subscribed topic, published topic, message type)`` of the relay.
LINK_TOPICS = (
    ("tip_measurement", "tip_measurement", "link/tip_measurement",
     "flexarm_interfaces/msg/TipMeasurement"),
    ("joint_command", "link/joint_command", "joint_command",
     "flexarm_interfaces/msg/JointCommand"),
)


class LinkError(ValueError):
    """A link parameter out of range, or a message that cannot be read."""


@dataclass(frozen=True)
class LinkConfig:
    """One direction-independent link: every message on every stream sees the same law.

    Parameters
    ----------
    delay : mean one-way delay, s (>= 0).
    jitter : standard deviation of the delay, s (>= 0).
    loss : fraction of messages dropped, in [0, 1).
    distribution : one of :data:`DISTRIBUTIONS`.
    seed : seed of every draw.
    fifo : keep the order of each stream (a message is never released before the one that
        arrived before it); False lets jitter reorder messages, as independent draws do.
    """

    delay: float = 0.0
    jitter: float = 0.0
    loss: float = 0.0
    distribution: str = "normal"
    seed: int = 0
    fifo: bool = False

    def __post_init__(self) -> None:
        for name in ("delay", "jitter"):
            value = getattr(self, name)
            if not (math.isfinite(value) and 0.0 <= value <= 10.0):
                raise LinkError(f"link {name} must be in [0, 10] s, got {value!r}")
        if not (math.isfinite(self.loss) and 0.0 <= self.loss < 1.0):
            raise LinkError(f"link loss must be a fraction in [0, 1), got {self.loss!r}")
        if self.distribution not in DISTRIBUTIONS:
            raise LinkError(f"link jitter distribution must be one of {', '.join(DISTRIBUTIONS)}, "
                            f"got {self.distribution!r}")

    @property
    def active(self) -> bool:
        """Whether the link changes anything (a zero link still costs one relay hop)."""
        return self.delay > 0 or self.jitter > 0 or self.loss > 0


class LinkModel:
    """The fate of each message on a :class:`LinkConfig` link."""

    def __init__(self, config: LinkConfig):
        self.config = config

    def _rng(self, stream: str, sequence: int, attempt: int = 0) -> random.Random:
        # A string seed is hashed with SHA-512: the same in every process and Python version.
        key = f"{self.config.seed}/{stream}/{int(sequence)}"
        return random.Random(key if attempt == 0 else f"{key}/{int(attempt)}")

    def draw(self, stream: str, sequence: int, attempt: int = 0) -> float | None:
        """Delay (s) of message ``sequence`` on ``stream``, or None when it is lost.

        ``attempt``: how many times the same message (stream and sequence) came to the link
        before; a re-sent message (lockstep re-sends what was not answered) gets a draw of its
        own, else a message dropped once would be dropped on every re-send and the lockstep
        loop would wait forever. The first attempt's draw is the one of (seed, stream,
        sequence) alone.
        """
        cfg = self.config
        rng = self._rng(stream, sequence, attempt)
        lost = rng.random() < cfg.loss
        sigma = cfg.jitter
        if cfg.distribution == "normal":
            delay = cfg.delay + sigma * rng.gauss(0.0, 1.0)
        elif cfg.distribution == "uniform":
            delay = cfg.delay + sigma * math.sqrt(3.0) * rng.uniform(-1.0, 1.0)
        else:  # exponential: shifted so that the mean is ``delay`` and the deviation ``jitter``
            delay = cfg.delay - sigma + (rng.expovariate(1.0 / sigma) if sigma > 0 else 0.0)
        return None if lost else max(0.0, delay)

    def draws(self, stream: str, sequences: Iterable[int]) -> dict[int, float | None]:
        """:meth:`draw` of many messages (the offline twin of a relay run)."""
        return {int(s): self.draw(stream, s) for s in sequences}


@dataclass
class StreamCounters:
    """What happened to the messages of one stream."""

    received: int = 0
    dropped: int = 0
    forwarded: int = 0
    unreadable: int = 0
    #: largest lateness of a release against its scheduled time, s
    max_release_lateness: float = 0.0
    #: messages that came again (same sequence: lockstep re-sends), each with a draw of its own
    repeated: int = 0


class DelayLine:
    """Messages in flight, released at arrival time + their drawn delay.

    Parameters
    ----------
    model : the link's :class:`LinkModel`.
    clock : monotonic clock in seconds (injectable for tests); default ``time.monotonic``.

    Thread-safe: ``push`` from the subscription callbacks, ``due``/``wait`` from the release
    thread.
    """

    def __init__(self, model: LinkModel, clock: Callable[[], float] = time.monotonic):
        self.model = model
        self.clock = clock
        self._heap: list[tuple[float, int, str, Any]] = []
        self._order = itertools.count()
        self._last_release: dict[str, float] = {}
        self._attempts: dict[tuple[str, int], int] = {}
        self._cond = threading.Condition()
        self._closed = False
        self.counters: dict[str, StreamCounters] = {}

    def _counter(self, stream: str) -> StreamCounters:
        counter = self.counters.get(stream)
        if counter is None:
            counter = self.counters[stream] = StreamCounters()
        return counter

    def push(self, stream: str, sequence: int | None, item: Any,
             now: float | None = None) -> float | None:
        """Queue ``item`` (arrived at ``now``); return its release time, or None when dropped.

        ``sequence`` None (a message that could not be read) passes with the configured mean
        delay and is counted as unreadable.
        """
        now = self.clock() if now is None else now
        with self._cond:
            counter = self._counter(stream)
            counter.received += 1
            if sequence is None:
                counter.unreadable += 1
                delay: float | None = self.model.config.delay
            else:
                attempt = self._attempts.get((stream, sequence), 0)
                self._attempts[(stream, sequence)] = attempt + 1
                if attempt:
                    counter.repeated += 1
                delay = self.model.draw(stream, sequence, attempt)
            if delay is None:
                counter.dropped += 1
                return None
            release = now + delay
            if self.model.config.fifo:
                release = max(release, self._last_release.get(stream, release))
                self._last_release[stream] = release
            heapq.heappush(self._heap, (release, next(self._order), stream, item))
            self._cond.notify()
            return release

    def next_release(self) -> float | None:
        with self._cond:
            return self._heap[0][0] if self._heap else None

    def due(self, now: float | None = None) -> list[tuple[str, Any, float]]:
        """Pop every message whose release time is <= ``now``: ``[(stream, item, release)]``."""
        now = self.clock() if now is None else now
        out = []
        with self._cond:
            while self._heap and self._heap[0][0] <= now:
                release, _, stream, item = heapq.heappop(self._heap)
                counter = self._counter(stream)
                counter.forwarded += 1
                counter.max_release_lateness = max(counter.max_release_lateness, now - release)
                out.append((stream, item, release))
        return out

    def wait(self, max_wait: float = 0.1) -> None:
        """Sleep until the next release is due, a new message arrives, or ``max_wait`` s pass."""
        with self._cond:
            if self._closed:
                return
            timeout = max_wait
            if self._heap:
                timeout = min(max_wait, max(0.0, self._heap[0][0] - self.clock()))
            if timeout > 0:
                self._cond.wait(timeout)

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    @property
    def closed(self) -> bool:
        return self._closed

    def in_flight(self) -> int:
        with self._cond:
            return len(self._heap)


def cdr_sequence(raw: bytes) -> int:
    """The ``sequence`` field of a serialized TipMeasurement or JointCommand (CDR bytes).

    Both messages start with a ``std_msgs/Header`` (int32 sec, uint32 nanosec, string frame_id)
    followed by ``uint64 sequence``; offsets are aligned relative to the end of the 4-byte
    encapsulation header.
    """
    if len(raw) < 16 or raw[0] != 0:
        raise LinkError("not a CDR message")
    endian = "<" if raw[1] & 1 else ">"
    (length,) = struct.unpack_from(endian + "I", raw, 4 + 8)
    offset = 8 + 4 + length  # body offset after sec, nanosec, the string's length and bytes
    offset = (offset + 7) & ~7
    if 4 + offset + 8 > len(raw):
        raise LinkError("CDR message too short for a sequence field")
    (sequence,) = struct.unpack_from(endian + "Q", raw, 4 + offset)
    return int(sequence)


# -- what the runner needs ----------------------------------------------------------------------
def observer_remap_args() -> list[str]:
    """ROS remapping arguments that put the observer behind the relay (after ``--ros-args``)."""
    return ["-r", "tip_measurement:=link/tip_measurement",
            "-r", "joint_command:=link/joint_command"]


def link_parameters(config: LinkConfig, timing_mode: str = "realtime") -> dict[str, Any]:
    """The relay node's parameters for ``config``."""
    values: dict[str, Any] = asdict(config)
    values["jitter_distribution"] = values.pop("distribution")
    values["timing_mode"] = timing_mode
    return values


def link_process_args(config: LinkConfig, timing_mode: str = "realtime",
                      priority: int = 0) -> list[str]:
    """Command line of the relay process for ``config`` (executable first).

    ``priority``: SCHED_FIFO priority of the relay's threads (0: the normal scheduler), as the
    plant's and observer's ``realtime_priority``.

    ``python -m`` rather than a look-up of ``link`` on PATH: coreutils has a ``link`` too.
    """
    argv = [sys.executable, "-m", "flexarm_bringup.link", "--ros-args"]
    for name, value in link_parameters(config, timing_mode).items():
        text = str(value).lower() if isinstance(value, bool) else repr(value)
        if isinstance(value, str):
            text = value
        argv += ["-p", f"{name}:={text}"]
    if priority:
        argv += ["-p", f"realtime_priority:={int(priority)}"]
    return argv


_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "µs": 1e-6}


def parse_seconds(text: str) -> float:
    """``'2ms'``, ``'0.5 ms'``, ``'0.002'`` or ``'2e-3s'`` -> seconds."""
    value = str(text).strip().lower()
    for unit in sorted(_UNITS, key=len, reverse=True):
        if value.endswith(unit):
            number, scale = value[: -len(unit)].strip(), _UNITS[unit]
            break
    else:
        number, scale = value, 1.0
    try:
        seconds = float(number) * scale
    except ValueError:
        raise LinkError(f"not a duration: {text!r} (e.g. 2ms, 500us, 0.002)") from None
    if not math.isfinite(seconds) or seconds < 0:
        raise LinkError(f"a duration must be finite and >= 0, got {text!r}")
    return seconds


def parse_fraction(text: str) -> float:
    """``'1%'`` or ``'0.01'`` -> 0.01."""
    value = str(text).strip()
    try:
        fraction = float(value[:-1]) / 100.0 if value.endswith("%") else float(value)
    except ValueError:
        raise LinkError(f"not a fraction: {text!r} (e.g. 1%, 0.01)") from None
    if not (math.isfinite(fraction) and 0.0 <= fraction < 1.0):
        raise LinkError(f"a loss must be in [0, 1) (0-100 %), got {text!r}")
    return fraction


# -- the node -----------------------------------------------------------------------------------
PARAMETER_DESCRIPTIONS: Mapping[str, str] = {
    "delay": "mean one-way delay of the link (s)",
    "jitter": "standard deviation of the delay (s)",
    "jitter_distribution": "jitter distribution: " + ", ".join(DISTRIBUTIONS),
    "loss": "fraction of messages dropped, in [0, 1)",
    "seed": "seed of the per-message draws (a message's fate depends on seed, topic, sequence)",
    "fifo": "keep each topic's order (no reordering by jitter)",
    "timing_mode": "lockstep (reliable QoS) or realtime (best effort) control topics",
}


def _make_node_class():
    from rclpy.node import Node

    class LinkRelay(Node):
        """The relay node; see the module docstring."""

        def __init__(self, **kwargs: Any) -> None:
            from flexarm_interfaces.msg import JointCommand, TipMeasurement
            from flexarm_plant.ros_support import control_qos, declare, declare_priority

            super().__init__("link", **kwargs)
            defaults = LinkConfig()
            values = {
                "delay": declare(self, "delay", defaults.delay, PARAMETER_DESCRIPTIONS["delay"],
                                 read_only=True, fp_range=(0.0, 10.0)),
                "jitter": declare(self, "jitter", defaults.jitter,
                                  PARAMETER_DESCRIPTIONS["jitter"], read_only=True,
                                  fp_range=(0.0, 10.0)),
                "distribution": declare(self, "jitter_distribution", defaults.distribution,
                                        PARAMETER_DESCRIPTIONS["jitter_distribution"],
                                        read_only=True),
                "loss": declare(self, "loss", defaults.loss, PARAMETER_DESCRIPTIONS["loss"],
                                read_only=True, fp_range=(0.0, 0.999)),
                "seed": declare(self, "seed", defaults.seed, PARAMETER_DESCRIPTIONS["seed"],
                                read_only=True),
                "fifo": declare(self, "fifo", defaults.fifo, PARAMETER_DESCRIPTIONS["fifo"],
                                read_only=True),
            }
            self.realtime_priority = declare_priority(self)  # applied by run_node's spin
            mode = declare(self, "timing_mode", "realtime", PARAMETER_DESCRIPTIONS["timing_mode"],
                           read_only=True)
            if mode not in ("lockstep", "realtime"):
                raise LinkError(f"timing_mode must be lockstep or realtime, got {mode!r}")
            self.config = LinkConfig(**values)
            self.line = DelayLine(LinkModel(self.config))
            classes = {"tip_measurement": TipMeasurement, "joint_command": JointCommand}
            self._link_publishers: dict[str, Any] = {}
            self._link_subscriptions = []
            for stream, subscribed, published, _ in LINK_TOPICS:
                cls = classes[stream]
                self._link_publishers[stream] = self.create_publisher(
                    cls, published, control_qos(mode))
                self._link_subscriptions.append(self.create_subscription(
                    cls, subscribed, self._make_callback(stream),
                    control_qos(mode, subscription=True), raw=True))
            self._thread = threading.Thread(target=self._release_loop, name="link-release",
                                            daemon=True)
            self._thread.start()
            self.get_logger().info(
                f"link: delay {self.config.delay * 1e3:g} ms, jitter {self.config.jitter * 1e3:g} "
                f"ms ({self.config.distribution}), loss {self.config.loss * 100:g} %, "
                f"seed {self.config.seed}")

        def _make_callback(self, stream: str):
            line = self.line

            def on_message(raw: bytes) -> None:
                now = line.clock()
                try:
                    sequence: int | None = cdr_sequence(raw)
                except LinkError:
                    sequence = None
                line.push(stream, sequence, raw, now)

            return on_message

        def _release_loop(self) -> None:
            publishers = self._link_publishers
            line = self.line
            while not line.closed:
                for stream, raw, _ in line.due():
                    try:
                        publishers[stream].publish(raw)
                    except Exception:  # noqa: BLE001 - the context is going away at shutdown
                        if line.closed or not self.context.ok():
                            return
                        raise
                line.wait()

        def report(self) -> dict[str, Any]:
            return {"node": "link", "config": asdict(self.config),
                    "in_flight": self.line.in_flight(),
                    "streams": {k: asdict(v) for k, v in self.line.counters.items()}}

        def destroy_node(self) -> None:
            self.line.close()
            self._thread.join(timeout=2.0)
            super().destroy_node()

    return LinkRelay


def main(args: list[str] | None = None) -> int:
    from flexarm_plant.ros_support import run_node

    relay_class = _make_node_class()
    return run_node(relay_class, "link", args)


if __name__ == "__main__":
    sys.exit(main())


__all__ = [
    "DISTRIBUTIONS", "LINK_TOPICS", "DelayLine", "LinkConfig", "LinkError", "LinkModel",
    "StreamCounters", "cdr_sequence", "link_parameters", "link_process_args", "main",
    "observer_remap_args", "parse_fraction", "parse_seconds",
]
