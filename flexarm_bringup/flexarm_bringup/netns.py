"""Two network namespaces joined by a veth pair, with packet loss by nftables (root only).

    with LinkNamespaces(loss_percent=5) as link:
        plant = subprocess.Popen(link.command("a", ["plant", ...]), env=link.environment("a"))
        observer = subprocess.Popen(link.command("b", ["observer", ...]),
                                    env=link.environment("b"))
        ...
    # namespaces, veth and nftables tables are gone here, also after an exception

Side ``a`` (the plant's) gets ``10.231.0.1/24`` on its end of the veth, side ``b`` (the
observer's) ``10.231.0.2/24``; the addresses exist only inside the two namespaces, which
nothing else can reach. DDS runs over UDP between them with a Fast DDS profile that announces
the veth address and discovers the other side by unicast, no multicast
(:mod:`flexarm_bringup.fastdds`). Loss: a table ``inet flexarm_link`` in each namespace drops
``loss_percent`` % of the UDP packets leaving through the veth (``numgen random mod 100 < N``,
or ``numgen inc`` for an exact every-N-in-100 pattern), with counters. Delay and jitter are the
relay's (:mod:`flexarm_bringup.link`): this kernel has no ``tc netem``.

:func:`unavailable` says why the variant cannot run here (not root, no ``ip``, no ``nft``, no
namespaces), so callers and tests can skip with the reason.
"""

from __future__ import annotations

import ctypes
import ipaddress
import itertools
import json
import math
import os
import re
import shutil
import signal
import subprocess
import tempfile
import time
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path

from .fastdds import (
    LEGACY_PROFILE_VARIABLE,
    interface_profile_xml,
    profile_environment,
    write_profile,
)

TABLE = "flexarm_link"
PREFIX = "flexarm-link"
DEFAULT_ADDRESSES = ("10.231.0.1", "10.231.0.2")
LOSS_MODES = ("random", "periodic")
CLONE_NEWNET = 0x40000000  # setns(2) namespace type
_counter = itertools.count()


class NetnsError(RuntimeError):
    """A namespace, link or rule could not be made."""


def _run(argv: Sequence[str], *, input_text: str | None = None,
         check: bool = True) -> subprocess.CompletedProcess:
    done = subprocess.run(list(argv), input=input_text, capture_output=True, text=True,
                          timeout=20, check=False)
    if check and done.returncode != 0:
        raise NetnsError(f"{' '.join(argv)}: {done.stderr.strip() or done.returncode}")
    return done


def unavailable() -> str | None:
    """Why the namespace variant cannot run on this machine, or None when it can."""
    if os.geteuid() != 0:
        return "needs root (network namespaces and nftables)"
    for tool in ("ip", "nft"):
        if shutil.which(tool) is None:
            return f"no '{tool}' command (iproute2 / nftables not installed)"
    probe = f"{PREFIX}-probe-{os.getpid()}"
    made = _run(["ip", "netns", "add", probe], check=False)
    if made.returncode != 0:
        return f"cannot create a network namespace: {made.stderr.strip()}"
    try:
        nft = _run(["ip", "netns", "exec", probe, "nft", "list", "tables"], check=False)
        if nft.returncode != 0:
            return f"nftables does not work in a namespace: {nft.stderr.strip()}"
    finally:
        _run(["ip", "netns", "delete", probe], check=False)
    return None


def namespaces() -> list[str]:
    """Names of the network namespaces that exist now."""
    done = _run(["ip", "-json", "netns", "list"], check=False)
    if done.returncode != 0 or not done.stdout.strip():
        return []
    return [entry["name"] for entry in json.loads(done.stdout)]


def root_tables() -> list[str]:
    """``family name`` of every nftables table in this (the caller's) namespace."""
    done = _run(["nft", "list", "tables"], check=False)
    return [line.removeprefix("table ").strip() for line in done.stdout.splitlines()
            if line.startswith("table ")]


def leftovers() -> list[str]:
    """Namespaces and tables of this module that still exist (none expected after a run)."""
    found = [f"netns {name}" for name in namespaces() if name.startswith(PREFIX)]
    found += [f"table {name}" for name in root_tables() if name.endswith(f" {TABLE}")]
    return found


def _loss_rule(loss_percent: float) -> tuple[int, int]:
    """``(modulus, below)`` of ``numgen ... mod modulus < below`` for ``loss_percent`` %.

    Whole percents keep ``mod 100``; other values use ``mod 10000`` (a resolution of 0.01 %).
    """
    percent = float(loss_percent)
    if not (math.isfinite(percent) and 0 <= percent <= 100):
        raise ValueError(f"loss_percent must be in 0..100, got {loss_percent}")
    if percent == int(percent):
        return 100, int(percent)
    hundredths = round(percent * 100)
    if abs(hundredths - percent * 100) > 1e-6:
        raise ValueError(f"nftables loss has a resolution of 0.01 %, got {loss_percent} %")
    return 10000, hundredths


def loss_ruleset(device: str, loss_percent: float, mode: str = "random") -> str:
    """The nftables table that drops ``loss_percent`` % of the UDP packets out of ``device``."""
    modulus, below = _loss_rule(loss_percent)
    if mode not in LOSS_MODES:
        raise ValueError(f"loss mode must be one of {', '.join(LOSS_MODES)}, got {mode!r}")
    generator = "random" if mode == "random" else "inc"
    return (f"table inet {TABLE} {{\n"
            f"  chain egress {{\n"
            f"    type filter hook output priority filter; policy accept;\n"
            f"    oifname \"{device}\" meta l4proto udp counter\n"
            f"    oifname \"{device}\" meta l4proto udp numgen {generator} mod {modulus} < "
            f"{below} counter drop\n"
            f"  }}\n"
            f"}}\n")


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale() -> list[str]:
    """Delete the namespaces of this module whose creating process is gone (a run killed with
    SIGKILL cannot clean up); those of live processes are left alone. Returns the names."""
    removed = []
    for name in namespaces():
        match = re.fullmatch(rf"{PREFIX}-(?:probe-)?(\d+)(?:-\d+-[ab])?", name)
        if match and not _pid_alive(int(match.group(1))):
            _run(["ip", "netns", "delete", name], check=False)
            removed.append(name)
    return removed


class LinkNamespaces:
    """Namespaces ``a`` and ``b`` joined by a veth pair; a context manager that removes them.

    Parameters
    ----------
    loss_percent : UDP packets dropped on the way out of each namespace, % (0-100; whole
        percents or hundredths of a percent).
    loss_mode : ``"random"`` (each packet independently) or ``"periodic"`` (exactly N in 100).
    addresses : the two veth addresses (side a, side b), inside a /24 of private space.
    work_dir : where the Fast DDS profiles are written (default: a temporary folder, removed).
    """

    def __init__(self, loss_percent: float = 0, *, loss_mode: str = "random",
                 addresses: tuple[str, str] = DEFAULT_ADDRESSES,
                 work_dir: str | os.PathLike[str] | None = None):
        loss_ruleset("x", loss_percent, loss_mode)  # validate now
        pair = [ipaddress.IPv4Interface(f"{a}/24") for a in addresses]
        if pair[0].network != pair[1].network or pair[0].ip == pair[1].ip:
            raise ValueError(f"the two veth addresses must differ within one /24, got {addresses}")
        self.loss_percent = float(loss_percent)
        self.loss_mode = loss_mode
        self.addresses = {"a": addresses[0], "b": addresses[1]}
        number = next(_counter)
        tag = f"{os.getpid()}-{number}"
        self.names = {"a": f"{PREFIX}-{tag}-a", "b": f"{PREFIX}-{tag}-b"}
        short = f"{os.getpid() % 100000}x{number % 1000}"
        self.devices = {"a": f"fxa{short}"[:15], "b": f"fxb{short}"[:15]}
        self._own_dir = work_dir is None
        self.work_dir = Path(work_dir) if work_dir else None
        self._made: list[str] = []
        self._tables: list[str] = []

    # -- lifecycle
    def __enter__(self) -> LinkNamespaces:
        try:
            self.setup()
        except BaseException:
            self.teardown()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.teardown()

    def setup(self) -> None:
        reason = unavailable()
        if reason:
            raise NetnsError(reason)
        if self.work_dir is None:
            self.work_dir = Path(tempfile.mkdtemp(prefix="flexarm-netns-"))
        for side in ("a", "b"):
            _run(["ip", "netns", "add", self.names[side]])
            self._made.append(self.names[side])
        _run(["ip", "link", "add", self.devices["a"], "netns", self.names["a"], "type", "veth",
              "peer", "name", self.devices["b"], "netns", self.names["b"]])
        for side in ("a", "b"):
            ns, dev = self.names[side], self.devices[side]
            _run(["ip", "-n", ns, "addr", "add", f"{self.addresses[side]}/24", "dev", dev])
            _run(["ip", "-n", ns, "link", "set", "lo", "up"])
            _run(["ip", "-n", ns, "link", "set", dev, "up"])
            if self.loss_percent:
                _run(["ip", "netns", "exec", ns, "nft", "-f", "-"],
                     input_text=loss_ruleset(dev, self.loss_percent, self.loss_mode))
                self._tables.append(ns)
        self._wait_until_up()
        for side in ("a", "b"):
            other = "b" if side == "a" else "a"
            write_profile(interface_profile_xml([self.addresses[side]],
                                                peers=[self.addresses[other]], allowlist=False),
                          self.profile_path(side))

    def _wait_until_up(self, timeout: float = 5.0) -> None:
        """Wait for both ends to be up (Fast DDS ignores an allowed address on a down link)."""
        deadline = time.monotonic() + timeout
        while True:
            states = []
            for side in ("a", "b"):
                done = _run(["ip", "-n", self.names[side], "-json", "link", "show", "dev",
                             self.devices[side]])
                states.append(json.loads(done.stdout)[0].get("operstate"))
            if all(state == "UP" for state in states):
                return
            if time.monotonic() > deadline:
                raise NetnsError(f"veth not up after {timeout} s: {states}")
            time.sleep(0.02)

    def teardown(self) -> None:
        """Delete the tables and namespaces made (the veth goes with them); never raises.

        SIGINT and SIGTERM are held back meanwhile (delivered afterwards), so a second Ctrl-C
        cannot leave a namespace behind.
        """
        held = {signal.SIGINT, signal.SIGTERM}
        previous = signal.pthread_sigmask(signal.SIG_BLOCK, held)
        try:
            self._teardown()
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, previous)

    def _teardown(self) -> None:
        for ns in self._tables:
            _run(["ip", "netns", "exec", ns, "nft", "delete", "table", "inet", TABLE],
                 check=False)
        self._tables.clear()
        for ns in reversed(self._made):
            _run(["ip", "netns", "delete", ns], check=False)
        self._made.clear()
        if self._own_dir and self.work_dir is not None:
            shutil.rmtree(self.work_dir, ignore_errors=True)
            self.work_dir = None

    # -- use
    def profile_path(self, side: str) -> Path:
        assert self.work_dir is not None
        return self.work_dir / f"fastdds-{side}.xml"

    def command(self, side: str, argv: Sequence[str]) -> list[str]:
        """``argv`` run inside the namespace of ``side`` (``a`` or ``b``)."""
        return ["ip", "netns", "exec", self.names[side], *argv]

    @contextmanager
    def entered(self, side: str) -> Iterator[None]:
        """This thread (and the threads and sockets it makes meanwhile) in the namespace of
        ``side``, with its Fast DDS profile in ``os.environ``; both are undone at the end.

        For a participant of the calling process (``flexarm run``'s monitor) beside the nodes
        of ``side``. setns(2) moves the calling thread only: call it from the thread that then
        creates the participant, before any participant of the process exists (Fast DDS reads
        its profile file once).
        """
        libc = ctypes.CDLL(None, use_errno=True)
        own = os.open("/proc/thread-self/ns/net", os.O_RDONLY)
        wanted = self.environment(side, {})
        dropped = ("ROS_STATIC_PEERS", LEGACY_PROFILE_VARIABLE)
        saved = {k: os.environ.get(k) for k in (*wanted, *dropped)}
        try:
            target = os.open(f"/run/netns/{self.names[side]}", os.O_RDONLY)
            try:
                if libc.setns(target, CLONE_NEWNET) != 0:
                    raise NetnsError(f"setns {self.names[side]}: "
                                     f"{os.strerror(ctypes.get_errno())}")
            finally:
                os.close(target)
            for key in dropped:
                os.environ.pop(key, None)
            os.environ.update(wanted)
            try:
                yield
            finally:
                for key, value in saved.items():
                    if value is None:
                        os.environ.pop(key, None)
                    else:
                        os.environ[key] = value
                if libc.setns(own, CLONE_NEWNET) != 0:
                    raise NetnsError(f"setns back: {os.strerror(ctypes.get_errno())}")
        finally:
            os.close(own)

    def environment(self, side: str, base: Mapping[str, str] | None = None) -> dict[str, str]:
        """``base`` (``os.environ``) with the Fast DDS profile of ``side`` (DDS over the veth)."""
        return profile_environment(self.profile_path(side), base)

    def veth_counters(self, side: str) -> dict[str, int]:
        """Packets and bytes sent and received on the veth end of ``side`` (the kernel's)."""
        done = _run(["ip", "-n", self.names[side], "-json", "-s", "link", "show", "dev",
                     self.devices[side]])
        stats = json.loads(done.stdout)[0]["stats64"]
        return {f"{way}_{unit}": int(stats[way][unit])
                for way in ("tx", "rx") for unit in ("packets", "bytes")}

    def counters(self, side: str) -> dict[str, int]:
        """Packets seen and dropped by the loss rule of ``side`` (zeros without a rule)."""
        if self.names[side] not in self._tables:
            return {"udp_packets": 0, "dropped": 0}
        done = _run(["ip", "netns", "exec", self.names[side], "nft", "-j", "list", "table",
                     "inet", TABLE])
        values = []
        for item in json.loads(done.stdout)["nftables"]:
            rule = item.get("rule")
            if not rule:
                continue
            for expr in rule["expr"]:
                if "counter" in expr:
                    values.append(int(expr["counter"]["packets"]))
        seen, dropped = (values + [0, 0])[:2]
        return {"udp_packets": seen, "dropped": dropped}
