"""The node graph's processes: ``plant``, ``observer`` (and a ``recorder``) as OS processes.

Process orchestration only (no rclpy in this module):

* the environment is passed on whole (the ROS 2 wheels need the inherited
  ``LD_LIBRARY_PATH``); ``ROS_DOMAIN_ID`` is kept when set, else a free domain is picked
  (:func:`pick_domain_id`) and reported; ``ROS_AUTOMATIC_DISCOVERY_RANGE`` is kept when set,
  else ``LOCALHOST`` (nothing leaves this machine);
* each node gets the case file and then a second parameter file with the run's overrides
  (a later file wins for the same ``/**/<node>`` key; ``-p name:=value`` would lose to the
  case file's node section): :meth:`GraphConfig.overrides`, which the launch file uses too;
* :meth:`Graph.stop` sends SIGINT to each process group, then SIGTERM, then SIGKILL, and
  :meth:`Graph.reports` collects each node's final report (a ``FLEXARM_REPORT {json}`` line).

:mod:`.graph` runs a whole experiment on top of this (start order, the monitor, the summary).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import random
import shutil
import signal
import socket
import subprocess
import sys
import threading
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from .cases import case_path

REPORT_PREFIX = "FLEXARM_REPORT "
DOMAIN_RANGE = (1, 101)  # 0 is left to interactive use; above 101 the ports collide or overflow
NODE_EXECUTABLES = {
    "plant": ("flexarm_plant", "plant", "flexarm_plant.plant_node"),
    "observer": ("flexarm_observer", "observer", "flexarm_observer.observer_node"),
}


class GraphError(RuntimeError):
    """The graph could not be started or did not behave (the message says which node and why).

    ``node`` names the process that exited, when that was the cause.
    """

    def __init__(self, message: str, node: str | None = None):
        super().__init__(message)
        self.node = node


# -- environment
def _domain_ports(domain: int, participants: int = 8) -> list[int]:
    """Fast DDS unicast discovery ports of the first participants of ``domain`` (RTPS port rule)."""
    base = 7400 + 250 * domain
    return [base + 10 + 2 * i for i in range(participants)]


def domain_in_use(domain: int) -> bool:
    """True when a DDS participant on this machine holds one of the domain's discovery ports."""
    for port in _domain_ports(domain):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            try:
                sock.bind(("0.0.0.0", port))
            except OSError:
                return True
    return False


def pick_domain_id(rng: random.Random | None = None) -> int:
    """A ``ROS_DOMAIN_ID`` in 1..101 that no local participant uses right now."""
    rng = rng or random.Random()
    candidates = list(range(DOMAIN_RANGE[0], DOMAIN_RANGE[1] + 1))
    rng.shuffle(candidates)
    for domain in candidates:
        if not domain_in_use(domain):
            return domain
    raise GraphError("no free ROS_DOMAIN_ID in 1..101 on this machine")


def graph_environment(domain_id: int | None = None, base: Mapping[str, str] | None = None
                      ) -> tuple[dict[str, str], int, bool]:
    """``(env, domain_id, picked)``: the whole environment, with the domain and discovery range set.

    ``domain_id`` (e.g. ``--domain-id``) wins, then ``ROS_DOMAIN_ID`` from the environment, else a
    free one is picked (``picked`` is then True). ``ROS_AUTOMATIC_DISCOVERY_RANGE`` defaults to
    ``LOCALHOST``.
    """
    env = dict(os.environ if base is None else base)
    picked = False
    if domain_id is None:
        value = env.get("ROS_DOMAIN_ID", "").strip()
        if value:
            try:
                domain_id = int(value)
            except ValueError:
                raise GraphError(f"ROS_DOMAIN_ID must be an integer, got {value!r}") from None
        else:
            domain_id = pick_domain_id()
            picked = True
    if not 0 <= int(domain_id) <= 232:
        raise GraphError(f"ROS_DOMAIN_ID must be in 0..232 (0..101 recommended), got {domain_id}")
    env["ROS_DOMAIN_ID"] = str(int(domain_id))
    if not env.get("ROS_AUTOMATIC_DISCOVERY_RANGE"):
        env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env.setdefault("OPENBLAS_NUM_THREADS", "1")
    env.setdefault("PYTHONUNBUFFERED", "1")
    return env, int(domain_id), picked


def node_command(node: str) -> list[str]:
    """How to start ``node`` (plant, observer): its installed executable, else ``python -m``."""
    package, executable, module = NODE_EXECUTABLES[node]
    path = shutil.which(executable)
    if path:
        return [path]
    return [sys.executable, "-m", module]


def recorder_command() -> list[str]:
    path = shutil.which("recorder")
    if path:
        return [path]
    return [sys.executable, "-m", "flexarm_bringup.recorder"]


# -- processes
@dataclass
class NodeProcess:
    """One child process; stdout and stderr go to ``log_path``."""

    name: str
    argv: list[str]
    popen: subprocess.Popen
    log_path: Path

    def alive(self) -> bool:
        return self.popen.poll() is None

    def output(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")
        except FileNotFoundError:
            return ""

    def report(self) -> dict | None:
        """The node's final report (the last ``FLEXARM_REPORT`` line), if it printed one."""
        found = None
        for line in self.output().splitlines():
            if line.startswith(REPORT_PREFIX):
                try:
                    found = json.loads(line[len(REPORT_PREFIX):])
                except json.JSONDecodeError:
                    pass
        return found

    def tail(self, lines: int = 30) -> str:
        return "\n".join(self.output().splitlines()[-lines:])

    def stop(self, grace: float = 5.0) -> int | None:
        """SIGINT, then SIGTERM, then SIGKILL to the process group, ``grace`` seconds apart."""
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
            if self.popen.poll() is not None:
                break
            try:
                os.killpg(self.popen.pid, sig)
            except ProcessLookupError:
                break
            try:
                self.popen.wait(timeout=grace)
            except subprocess.TimeoutExpired:
                continue
        return self.popen.poll()


@contextlib.contextmanager
def _deferred_interrupts():
    """SIGINT and SIGTERM that arrive inside the block act at its end (main thread only).

    The handlers are swapped, not the signal mask: a child forked inside would inherit a
    blocked mask.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    pending: list[tuple[int, Any]] = []
    previous = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    for sig in previous:
        signal.signal(sig, lambda signum, frame: pending.append((signum, frame)))
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        for signum, frame in pending[:1]:
            handler = previous[signum]
            if callable(handler):
                handler(signum, frame)
            elif handler == signal.SIG_DFL and signum == signal.SIGINT:
                raise KeyboardInterrupt
            elif handler == signal.SIG_DFL:
                signal.raise_signal(signum)


def _spawn(name: str, argv: list[str], env: Mapping[str, str], log_dir: Path) -> NodeProcess:
    log_path = log_dir / f"{name}.log"
    with open(log_path, "wb") as log:
        popen = subprocess.Popen(
            argv, env=dict(env), stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
            start_new_session=True)  # own process group: signals reach the node, not us
    return NodeProcess(name, argv, popen, log_path)


#: The realtime graph's actuation delay (s). The observer models it (``delay_compensated``), so it
#: can exceed the VM's stalls (10-25 ms seen) at little cost: offline at the paper's beta = 0,
#: Fig 8 settles in 5.68 s at dt = 4 ms and 5.73 s at 1 ms with it (5.18 s and 5.49 s without
#: any delay); at the default beta = 0.002, 5.72 s at 4 ms.
REALTIME_ACTUATION_DELAY = 0.012

#: The realtime plant's default measurement rate (its parameter ``measurement_rate_hz``).
DEFAULT_MEASUREMENT_RATE_HZ = 1000.0


@dataclass
class GraphConfig:
    """What to run. ``sample_period`` None keeps the case's; the dicts override node parameters."""

    case: str
    mode: str = "realtime"
    sample_period: float | None = None
    duration: float | None = None  # plant stop_time (plant time); None: until stopped
    plant_parameters: dict[str, Any] = field(default_factory=dict)
    observer_parameters: dict[str, Any] = field(default_factory=dict)
    record: str | None = None
    record_storage: str = "mcap"
    recorder_priority: int = 0  # SCHED_FIFO of the recorder (realtime --priority N: N - 1)
    min_state_subscribers: int = 0  # listeners besides a recorder (the runner's Monitor: 1)
    start_on_request: bool = False  # the plant waits for ~/start (the runner calls it)
    #: realtime: the plant applies a command this long after its measurement, and the observer
    #: runs the delay_compensated loop for it (None: the nodes' own parameters)
    actuation_delay: float | None = REALTIME_ACTUATION_DELAY
    link: Any = None  # a flexarm_bringup.link.LinkConfig: a relay between plant and observer
    #: plant in one network namespace, observer (and relay, recorder, the runner's monitor) in
    #: another, joined by a veth (:class:`~.netns.LinkNamespaces`); ``link.loss`` by nftables
    netns: bool = False

    def relay_link(self) -> Any:
        """The ``LinkConfig`` of the relay to start, or None (no relay).

        Without ``netns``: ``link`` as given (a relay whenever a link is asked for). With it the
        veth's nftables rule does the loss, so the relay runs only for a delay or a jitter, and
        loses nothing itself.
        """
        if self.link is None:
            return None
        if not self.netns:
            return self.link
        if self.link.delay == 0 and self.link.jitter == 0:
            return None
        from dataclasses import replace

        return replace(self.link, loss=0.0)

    def link_description(self) -> dict[str, Any] | None:
        """What stands between plant and observer: ``{"delay_s", "jitter_s", "loss", "loss_by",
        "netns", "relay"}``, or None for the plain graph (one host, no relay)."""
        if self.link is None and not self.netns:
            return None
        delay = self.link.delay if self.link is not None else 0.0
        jitter = self.link.jitter if self.link is not None else 0.0
        loss = self.link.loss if self.link is not None else 0.0
        return {"delay_s": delay, "jitter_s": jitter, "loss": loss,
                "loss_by": None if loss == 0 else ("nftables" if self.netns else "relay"),
                "netns": bool(self.netns), "relay": self.relay_link() is not None}

    def node_overrides(self) -> dict[str, dict[str, Any]]:
        """``{'plant': {...}, 'observer': {...}}``: the run's parameters on top of the case file.

        The launch file passes exactly these too (``launch/flexarm.launch.py``).
        """
        if self.mode not in ("lockstep", "realtime"):
            raise GraphError(f"mode must be lockstep or realtime, got {self.mode!r}")
        plant: dict[str, Any] = {"timing_mode": self.mode}
        observer: dict[str, Any] = {"timing_mode": self.mode,
                                    "use_sim_time": self.mode == "lockstep"}
        if self.sample_period is not None:
            observer["sample_period"] = float(self.sample_period)
        if self.duration is not None:
            plant["stop_time"] = float(self.duration)
        subscribers = int(self.min_state_subscribers) + (1 if self.record else 0)
        if subscribers:
            plant["min_state_subscribers"] = subscribers
        if self.record:  # the recorder has the run from its first measurement on
            plant["min_tip_subscribers"] = 2  # the observer (or the relay) and the recorder
        if self.start_on_request:
            plant["start_on_request"] = True
        if self.mode == "realtime" and self.actuation_delay is not None:
            plant["actuation_delay"] = float(self.actuation_delay)
            observer["actuation_delay"] = float(self.actuation_delay)
            observer["loop_variant"] = "delay_compensated"
        if self.mode == "realtime" and self.sample_period is not None:
            self._align_plant_grid(plant, observer)
        plant.update(self.plant_parameters)
        observer.update(self.observer_parameters)
        return {"plant": plant, "observer": observer}

    def _align_plant_grid(self, plant: dict[str, Any], observer: dict[str, Any]) -> None:
        """Realtime: put ``sample_period`` on the plant's measurement grid.

        The observer samples the measurements stamped on its grid ``t_0 + k dt``; with the
        plant's default 1 kHz grid a period that is not a whole number of milliseconds never
        lands on a stamp (every sample would be off the grid). Unless the plant's rate or step
        is given, the grid becomes ``dt / n``, ``n`` the smallest whole number of steps of
        0.25-1 ms that divides ``dt`` in ns (measurements on every step; none: the default
        grid stays, and the observer counts its samples off the grid), and the actuation
        delay is rounded up to whole steps, for plant and observer alike, so that the observer
        models the delay the plant applies.
        """
        given = set(self.plant_parameters)
        if given & {"measurement_rate_hz", "integration_step"}:
            return
        dt_ns = int(round(float(self.sample_period) * 1e9))  # type: ignore[arg-type]
        default_ns = int(round(1e9 / DEFAULT_MEASUREMENT_RATE_HZ))
        if dt_ns % default_ns == 0:
            return  # a whole number of default steps: the default grid has it
        # the fewest steps of at most 1 ms that divide dt exactly in ns (plant stamps and the
        # observer's grid both count whole ns: a remainder would drift off the grid)
        first = max(1, -(-dt_ns // default_ns))
        n = next((k for k in range(first, 4 * first + 1) if dt_ns % k == 0), None)
        if n is None:  # no step of 0.25-1 ms divides it: the default grid (samples off it)
            return
        step = dt_ns / n * 1e-9
        plant["integration_step"] = step
        plant["measurement_rate_hz"] = 1.0 / step
        delay = plant.get("actuation_delay")
        if delay and "actuation_delay" not in given:
            aligned = math.ceil(float(delay) / step - 1e-6) * step
            plant["actuation_delay"] = aligned
            if "actuation_delay" not in self.observer_parameters:
                observer["actuation_delay"] = aligned

    def overrides(self) -> dict[str, dict[str, Any]]:
        """The second parameter file (``/**/<node>`` sections, which win over the case file's)."""
        return {f"/**/{node}": {"ros__parameters": values}
                for node, values in self.node_overrides().items()}


class Graph:
    """The processes of one run; use as a context manager (stops everything on exit)."""

    def __init__(self, config: GraphConfig, env: Mapping[str, str], work_dir: str | os.PathLike):
        self.config = config
        self.env = dict(env)
        self.work_dir = Path(work_dir)
        self.work_dir.mkdir(parents=True, exist_ok=True)
        self.processes: dict[str, NodeProcess] = {}
        self.case_file = case_path(config.case)
        self.overrides_file = self.work_dir / "overrides.yaml"
        self.ready_file = self.work_dir / "recorder-ready.json"
        self.recorder_report_file = self.work_dir / "recorder-report.json"
        #: a :class:`~.netns.LinkNamespaces` (``config.netns``): where each process runs
        self.namespaces: Any = None

    #: network namespace side of each process with ``config.netns``: the plant alone on side a,
    #: the observer and everything that listens or relays beside it on side b
    SIDES = {"plant": "a", "observer": "b", "link": "b", "recorder": "b"}

    def _start(self, name: str, argv: list[str]) -> NodeProcess:
        env = self.env
        if self.namespaces is not None:
            side = self.SIDES[name]
            argv = self.namespaces.command(side, argv)
            env = self.namespaces.environment(side, env)
        with _deferred_interrupts():  # a Ctrl-C between fork and this line would orphan it
            self.processes[name] = process = _spawn(name, argv, env, self.work_dir)
        return process

    def __enter__(self) -> Graph:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def _ros_args(self) -> list[str]:
        return ["--ros-args", "--params-file", str(self.case_file),
                "--params-file", str(self.overrides_file)]

    def start_recorder(self) -> None:
        if not self.config.record:
            return
        argv = [*recorder_command(), "--output", str(self.config.record),
                "--storage", self.config.record_storage, "--ready-file", str(self.ready_file),
                "--report", str(self.recorder_report_file), "--quiet",
                "--meta", f"case={self.config.case}", f"mode={self.config.mode}",
                f"sample_period={self.config.sample_period}",
                f"overrides={json.dumps(self.config.node_overrides())}"]
        if self.config.recorder_priority > 0:
            argv += ["--priority", str(self.config.recorder_priority)]
        self._start("recorder", argv)

    def start_node(self, name: str) -> None:
        if not self.overrides_file.exists():
            with open(self.overrides_file, "w", encoding="utf-8") as handle:
                yaml.safe_dump(self.config.overrides(), handle, sort_keys=False)
        argv = [*node_command(name), *self._ros_args()]
        relay = self.config.relay_link()
        if name == "observer" and relay is not None:
            from .link import link_process_args, observer_remap_args

            priority = int(self.config.observer_parameters.get("realtime_priority", 0))
            self._start("link", link_process_args(relay, self.config.mode, priority))
            argv += observer_remap_args()
        self._start(name, argv)

    def check_alive(self, optional: tuple[str, ...] = ()) -> list[str]:
        """Raise :class:`GraphError` if a process exited; those in ``optional`` are returned."""
        dead = []
        for name, proc in self.processes.items():
            if not proc.alive():
                if name in optional:
                    dead.append(name)
                    continue
                raise GraphError(f"{name} exited with {proc.popen.returncode}:\n{proc.tail()}",
                                 node=name)
        return dead

    def recorder_ready(self, topics: tuple[str, ...]) -> bool:
        """The recorder subscribes ``topics`` (true without a recorder, or once it has died)."""
        if "recorder" not in self.processes or not self.processes["recorder"].alive():
            return True
        try:
            ready = json.loads(self.ready_file.read_text())
        except (OSError, ValueError):
            return False
        return all(t in ready.get("subscribed", []) for t in topics)

    def stop(self, grace: float = 5.0) -> None:
        """Plant first (no more samples), then the link and the observer, the recorder last."""
        for name in ("plant", "link", "observer", "recorder"):
            proc = self.processes.get(name)
            if proc is not None:
                proc.stop(grace)

    def reports(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for name, proc in self.processes.items():
            if name == "recorder":
                try:
                    out[name] = json.loads(self.recorder_report_file.read_text())
                except (OSError, ValueError):
                    out[name] = None
            else:
                out[name] = proc.report()
        return out
