"""Fast DDS transport profiles: confine a node's sockets to loopback, or to one interface.

With ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` alone, rmw_fastrtps_cpp (Fast DDS 3.2.3) keeps
discovery on 127.0.0.1 but still binds its receive sockets on 0.0.0.0 and adds send sockets on
every interface (measured with ``ss -lunp``, see ``docs/network.md``). The profile
(:mod:`flexarm_plant.dds_profile`, re-exported here) replaces the built-in transports by one
UDPv4 transport allowed on the given addresses only, with unicast discovery to those addresses
(no multicast), so every socket is bound to them.

rmw_fastrtps appends transports of its own when the discovery range is LOCALHOST, which brings
the 0.0.0.0 sockets back; the profile therefore goes with ``ROS_AUTOMATIC_DISCOVERY_RANGE=
SYSTEM_DEFAULT`` (rmw leaves the participant to the profile, and the profile's discovery is
already confined to the listed addresses). :func:`profile_environment` sets both. Every flexarm
executable does this by default (:func:`default_dds_environment`; ``FLEXARM_LOOPBACK_PROFILE=0``
opts out).

    path = write_profile(loopback_profile_xml(), "/tmp/flexarm-loopback.xml")
    env = profile_environment(path)          # FASTDDS_DEFAULT_PROFILES_FILE=..., range
"""

from __future__ import annotations

import ipaddress
import os
from collections.abc import Mapping, MutableMapping
from pathlib import Path

# The profile builders live ROS-free in flexarm_plant (the node executables use them by default).
from flexarm_plant.dds_profile import DEFAULT_MAX_PARTICIPANTS as DEFAULT_MAX_PARTICIPANTS
from flexarm_plant.dds_profile import (
    DEFAULT_RECEIVE_BUFFER_BYTES as DEFAULT_RECEIVE_BUFFER_BYTES,
)
from flexarm_plant.dds_profile import LEGACY_PROFILE_VARIABLE as LEGACY_PROFILE_VARIABLE
from flexarm_plant.dds_profile import LOOPBACK as LOOPBACK
from flexarm_plant.dds_profile import OPT_OUT_VARIABLE as OPT_OUT_VARIABLE
from flexarm_plant.dds_profile import PROFILE_VARIABLE as PROFILE_VARIABLE
from flexarm_plant.dds_profile import confinement_skipped_because as confinement_skipped_because
from flexarm_plant.dds_profile import default_dds_environment as default_dds_environment
from flexarm_plant.dds_profile import interface_profile_xml as interface_profile_xml
from flexarm_plant.dds_profile import is_confined as is_confined
from flexarm_plant.dds_profile import loopback_profile_xml as loopback_profile_xml
from flexarm_plant.dds_profile import profile_variables as profile_variables
from flexarm_plant.dds_profile import write_profile as write_profile


def profile_environment(path: str | os.PathLike[str],
                        env: Mapping[str, str] | None = None) -> dict[str, str]:
    """A copy of ``env`` (``os.environ``) with :func:`profile_variables` set."""
    out = dict(os.environ if env is None else env)
    out.update(profile_variables(path))
    out.pop("ROS_STATIC_PEERS", None)  # the profile lists the peers
    out.pop(LEGACY_PROFILE_VARIABLE, None)
    return out


def confine_to_loopback(directory: str | os.PathLike[str],
                        env: MutableMapping[str, str] | None = None) -> dict[str, str]:
    """Write the loopback profile into ``directory`` and return the environment that uses it."""
    path = write_profile(loopback_profile_xml(), Path(directory) / "fastdds-loopback.xml")
    return profile_environment(path, env)


# -- what a process has bound -------------------------------------------------------------------
def _udp_table() -> dict[int, tuple[str, int]]:
    """{socket inode: (local address, port)} of the UDP sockets in this network namespace."""
    table: dict[int, tuple[str, int]] = {}
    for name in ("/proc/net/udp", "/proc/net/udp6"):
        try:
            lines = Path(name).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            fields = line.split()
            local, inode = fields[1], int(fields[9])
            hex_addr, hex_port = local.split(":")
            if len(hex_addr) == 8:
                address = str(ipaddress.IPv4Address(bytes.fromhex(hex_addr)[::-1]))
            else:
                words = bytes.fromhex(hex_addr)
                address = str(ipaddress.IPv6Address(b"".join(
                    words[i:i + 4][::-1] for i in range(0, 16, 4))))
            table[inode] = (address, int(hex_port, 16))
    return table


def _descendants(pid: int) -> set[int]:
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        ppid = int(stat.rsplit(")", 1)[1].split()[1])
        children.setdefault(ppid, []).append(int(entry.name))
    out, todo = set(), [pid]
    while todo:
        current = todo.pop()
        if current not in out:
            out.add(current)
            todo.extend(children.get(current, []))
    return out


def bound_udp_sockets(pid: int) -> list[tuple[str, int]]:
    """Local (address, port) of every UDP socket of process ``pid`` and its descendants."""
    inodes: set[int] = set()
    for process in _descendants(pid):
        fd_dir = Path(f"/proc/{process}/fd")
        try:
            entries = list(fd_dir.iterdir())
        except OSError:
            continue
        for fd in entries:
            try:
                target = os.readlink(fd)
            except OSError:
                continue
            if target.startswith("socket:["):
                inodes.add(int(target[8:-1]))
    table = _udp_table()
    return sorted(table[i] for i in inodes if i in table)


# -- who holds a domain's participant ports ----------------------------------------------------
def participant_ports(domain_id: int, participants: int = DEFAULT_MAX_PARTICIPANTS
                      ) -> dict[int, tuple[int, str]]:
    """{UDP port: (participant id, "metatraffic" | "user")} of the RTPS well-known unicast ports.

    RTPS 2.2 §9.6.1.1 with the default constants: PB = 7400, DG = 250, PG = 2, d1 = 10, d3 = 11;
    metatraffic unicast port = PB + DG·domain + d1 + PG·id, user unicast = ... + d3 + PG·id.
    Fast DDS and Cyclone DDS (``ParticipantIndex auto``) both take these ports by id.
    """
    base = 7400 + 250 * int(domain_id)
    ports: dict[int, tuple[int, str]] = {}
    for pid in range(int(participants)):
        ports[base + 10 + 2 * pid] = (pid, "metatraffic")
        ports[base + 11 + 2 * pid] = (pid, "user")
    return ports


def domain_port_holders(domain_id: int) -> list[dict[str, object]]:
    """Every UDP socket on a participant port of ``domain_id`` in this network namespace.

    Each entry: ``port``, ``participant_id``, ``kind``, ``address``, ``pids`` (processes holding
    the socket; empty when not ours to see), ``comm`` (their names). Two entries on one port are
    a port clash (sockets sharing a port split its datagrams); a process that is no flexarm
    node on a low id is a foreign participant (e.g. Cyclone DDS with ``ParticipantIndex auto``).
    """
    ports = participant_ports(domain_id)
    table = {inode: local for inode, local in _udp_table().items() if local[1] in ports}
    owners: dict[int, set[int]] = {}
    if table:
        for entry in Path("/proc").iterdir():
            if not entry.name.isdigit():
                continue
            try:
                fds = list((entry / "fd").iterdir())
            except OSError:
                continue
            for fd in fds:
                try:
                    target = os.readlink(fd)
                except OSError:
                    continue
                if target.startswith("socket:[") and int(target[8:-1]) in table:
                    owners.setdefault(int(target[8:-1]), set()).add(int(entry.name))
    out = []
    for inode, (address, port) in sorted(table.items(), key=lambda item: item[1][1]):
        pids = sorted(owners.get(inode, ()))
        comm = []
        for pid in pids:
            try:
                comm.append(Path(f"/proc/{pid}/comm").read_text().strip())
            except OSError:
                comm.append("?")
        participant, kind = ports[port]
        out.append({"port": port, "participant_id": participant, "kind": kind,
                    "address": address, "pids": pids, "comm": comm})
    return out
