"""Fast DDS transport profiles: confine a node's sockets to loopback, or to one interface.

With ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` alone, rmw_fastrtps_cpp (Fast DDS 3.2.3) keeps
discovery on 127.0.0.1 but still binds its receive sockets on 0.0.0.0 and adds send sockets on
every interface (measured with ``ss -lunp``, see ``docs/network.md``). The profile written here
replaces the built-in transports by one UDPv4 transport allowed on the given addresses only, with
unicast discovery to those addresses (no multicast), so every socket is bound to them.

rmw_fastrtps adds a transport of its own when the discovery range is LOCALHOST, which brings the
0.0.0.0 sockets back; the profile therefore goes with ``ROS_AUTOMATIC_DISCOVERY_RANGE=
SYSTEM_DEFAULT`` (rmw leaves the participant to the profile, and the profile's discovery is
already confined to the listed addresses). :func:`profile_environment` sets both.

    path = write_profile(loopback_profile_xml(), "/tmp/flexarm-loopback.xml")
    env = profile_environment(path)          # FASTDDS_DEFAULT_PROFILES_FILE=..., range
"""

from __future__ import annotations

import ipaddress
import os
from collections.abc import Iterable, Mapping, MutableMapping
from pathlib import Path
from xml.sax.saxutils import escape

#: Participants on one host that unicast discovery can reach (Fast DDS probes the ports of
#: participant ids 0..N-1 at every peer address).
DEFAULT_MAX_PARTICIPANTS = 32
LOOPBACK = "127.0.0.1"
PROFILE_VARIABLE = "FASTDDS_DEFAULT_PROFILES_FILE"
#: Fast DDS 2's name of the variable: rmw_fastrtps prefers it (with a deprecation warning) when set.
LEGACY_PROFILE_VARIABLE = "FASTRTPS_DEFAULT_PROFILES_FILE"


def _address(value: str) -> str:
    return str(ipaddress.IPv4Address(str(value).strip()))


def _locators(addresses: Iterable[str], indent: str) -> str:
    return "\n".join(f"{indent}<locator><udpv4><address>{escape(a)}</address></udpv4></locator>"
                     for a in addresses)


def interface_profile_xml(addresses: Iterable[str], peers: Iterable[str] = (), *,
                          max_participants: int = DEFAULT_MAX_PARTICIPANTS,
                          profile_name: str = "flexarm_confined",
                          allowlist: bool = True) -> str:
    """A default participant profile bound to ``addresses`` with unicast discovery to ``peers``.

    Parameters
    ----------
    addresses : IPv4 addresses of this host the transport may use (the interface allowlist;
        also the unicast locators the participant announces).
    peers : IPv4 addresses of the other hosts to discover (initial peers); this host's own
        addresses are always included, so participants on the same host find each other.
    max_participants : participants per host that discovery reaches (ports probed per peer).
    profile_name : the profile's name (it is the default profile of every participant).
    allowlist : restrict the transport to ``addresses`` (interface allowlist). Without it the
        sockets bind 0.0.0.0 but discovery and data still use only the listed addresses; that is
        what a network namespace needs, where the veth is the only interface anyway: with the
        allowlist on the veth address, two participants in two namespaces of one host did not
        discover each other (0 messages), Fast DDS 3.2.3.
    """
    own = [_address(a) for a in addresses]
    if not own:
        raise ValueError("at least one address is needed")
    everyone = list(dict.fromkeys(own + [_address(p) for p in peers]))
    if not 1 <= int(max_participants) <= 120:
        raise ValueError(f"max_participants must be in 1..120, got {max_participants}")
    allow = ""
    if allowlist:
        allow = "\n".join(["        <interfaceWhiteList>",
                           *(f"          <address>{escape(a)}</address>" for a in own),
                           "        </interfaceWhiteList>\n"])
    return f"""<?xml version="1.0" encoding="UTF-8"?>
<!-- flexarm: every socket of the participant on {', '.join(own)}; unicast discovery only. -->
<dds xmlns="http://www.eprosima.com">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>flexarm_udp</transport_id>
        <type>UDPv4</type>
        <maxInitialPeersRange>{int(max_participants)}</maxInitialPeersRange>
{allow}      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="{escape(profile_name)}" is_default_profile="true">
      <rtps>
        <userTransports>
          <transport_id>flexarm_udp</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
        <builtin>
          <avoid_builtin_multicast>true</avoid_builtin_multicast>
          <initialPeersList>
{_locators(everyone, "            ")}
          </initialPeersList>
          <metatrafficUnicastLocatorList>
{_locators(own, "            ")}
          </metatrafficUnicastLocatorList>
        </builtin>
        <defaultUnicastLocatorList>
{_locators(own, "          ")}
        </defaultUnicastLocatorList>
      </rtps>
    </participant>
  </profiles>
</dds>
"""


def loopback_profile_xml(*, max_participants: int = DEFAULT_MAX_PARTICIPANTS) -> str:
    """The profile that binds every socket to 127.0.0.1 (this host only)."""
    return interface_profile_xml([LOOPBACK], max_participants=max_participants,
                                 profile_name="flexarm_loopback")


def write_profile(xml: str, path: str | os.PathLike[str]) -> Path:
    """Write ``xml`` to ``path`` (atomically) and return the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(xml, encoding="utf-8")
    tmp.replace(path)
    return path


def profile_variables(path: str | os.PathLike[str]) -> dict[str, str]:
    """The environment variables that make every Fast DDS participant use the profile at ``path``.

    ``FASTDDS_DEFAULT_PROFILES_FILE`` and
    ``ROS_AUTOMATIC_DISCOVERY_RANGE=SYSTEM_DEFAULT`` (rmw then adds no transport of its own; the
    profile's discovery reaches only the addresses it lists).
    """
    value = str(Path(path).resolve())
    variables = {PROFILE_VARIABLE: value}
    variables["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "SYSTEM_DEFAULT"
    return variables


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
