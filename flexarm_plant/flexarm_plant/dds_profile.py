"""Fast DDS participant profiles that confine a process's sockets, and the environment defaults.

ROS-free (no rclpy import): the node executables call :func:`default_dds_environment` before
``rclpy.init``; ``flexarm_bringup.fastdds`` re-exports the profile builders.

What rmw_fastrtps_cpp 9.3 (Fast DDS 3.2.3, the Kilted wheels) does with
``ROS_AUTOMATIC_DISCOVERY_RANGE``:

* ``LOCALHOST``: it switches the built-in transports off and *appends* a shared-memory transport
  and an unrestricted UDPv4 transport to the profile's own transports, adds an empty (any
  address) metatraffic unicast locator and 127.0.0.1 as initial peer. Discovery stays on
  loopback, but the receive sockets bind 0.0.0.0 and send sockets open on every interface,
  whatever the XML profile says.
* ``SYSTEM_DEFAULT``: it leaves the participant to the XML default profile.

So a process is confined to loopback by the profile of :func:`loopback_profile_xml` together
with ``SYSTEM_DEFAULT``: one UDPv4 transport with the interface allowlist 127.0.0.1, the
built-in transports off, unicast discovery to 127.0.0.1 (no multicast).
:func:`default_dds_environment` does that for every flexarm executable when the range is (or
defaults to) LOCALHOST and the user has configured no Fast DDS profile, transport or peers of
their own; ``FLEXARM_LOOPBACK_PROFILE=0`` opts out (plain LOCALHOST).
"""

from __future__ import annotations

import hashlib
import ipaddress
import os
import sys
import tempfile
from collections.abc import Iterable, MutableMapping
from pathlib import Path
from xml.sax.saxutils import escape

#: Participants on one host that unicast discovery can reach (Fast DDS probes the ports of
#: participant ids 0..N-1 at every peer address; rmw uses 32 in LOCALHOST mode too).
DEFAULT_MAX_PARTICIPANTS = 32
LOOPBACK = "127.0.0.1"
RANGE_VARIABLE = "ROS_AUTOMATIC_DISCOVERY_RANGE"
#: The discovery range every flexarm executable uses when the environment does not set one:
#: rcl's own default (SUBNET) multicasts out of the machine's interface.
DEFAULT_DISCOVERY_RANGE = "LOCALHOST"
PROFILE_VARIABLE = "FASTDDS_DEFAULT_PROFILES_FILE"
#: Fast DDS 2's name of the variable: rmw_fastrtps prefers it (with a deprecation warning) when set.
LEGACY_PROFILE_VARIABLE = "FASTRTPS_DEFAULT_PROFILES_FILE"
#: Set to 0 (or off, false, no) to keep plain LOCALHOST discovery without the loopback profile.
OPT_OUT_VARIABLE = "FLEXARM_LOOPBACK_PROFILE"
#: Settings of the user's own that the loopback profile would override or silently drop: when
#: any is set, the environment is left as it is.
USER_DDS_VARIABLES = (PROFILE_VARIABLE, LEGACY_PROFILE_VARIABLE, "RMW_FASTRTPS_USE_QOS_FROM_XML",
                      "FASTDDS_BUILTIN_TRANSPORTS", "ROS_STATIC_PEERS", "ROS_DISCOVERY_SERVER",
                      "FASTDDS_ENVIRONMENT_FILE")
FASTRTPS_RMW = "rmw_fastrtps_cpp"
#: Receive socket buffer every participant asks for (bytes; the kernel caps it at
#: ``net.core.rmem_max``). With the system default (212,992 bytes, about 160 small datagrams on
#: loopback), a recorder or monitor subscribed to the 1 kHz topics of a realtime run lost
#: best-effort measurements whenever its receive thread waited some 30 ms for a core: 38 of
#: 10,001 in a 10 s run, with 4,176 ``UdpRcvbufErrors``, on the 2-core test VM.
DEFAULT_RECEIVE_BUFFER_BYTES = 4 * 1024 * 1024


def _address(value: str) -> str:
    return str(ipaddress.IPv4Address(str(value).strip()))


def _locators(addresses: Iterable[str], indent: str) -> str:
    return "\n".join(f"{indent}<locator><udpv4><address>{escape(a)}</address></udpv4></locator>"
                     for a in addresses)


def interface_profile_xml(addresses: Iterable[str], peers: Iterable[str] = (), *,
                          max_participants: int = DEFAULT_MAX_PARTICIPANTS,
                          profile_name: str = "flexarm_confined",
                          allowlist: bool = True,
                          receive_buffer_bytes: int = DEFAULT_RECEIVE_BUFFER_BYTES) -> str:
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
    receive_buffer_bytes : size of every receive socket buffer the participant opens (bytes;
        0: the system default). Linux grants at most ``net.core.rmem_max``.
    """
    own = [_address(a) for a in addresses]
    if not own:
        raise ValueError("at least one address is needed")
    everyone = list(dict.fromkeys(own + [_address(p) for p in peers]))
    if not 1 <= int(max_participants) <= 120:
        raise ValueError(f"max_participants must be in 1..120, got {max_participants}")
    if not 0 <= int(receive_buffer_bytes) <= 2**31 - 1:
        raise ValueError(f"receive_buffer_bytes must be in 0..2**31-1, got {receive_buffer_bytes}")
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
        <receiveBufferSize>{int(receive_buffer_bytes)}</receiveBufferSize>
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
    """Write ``xml`` to ``path`` (atomically, safe against concurrent writers) and return it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    tmp.write_text(xml, encoding="utf-8")
    tmp.replace(path)
    return path


def profile_variables(path: str | os.PathLike[str]) -> dict[str, str]:
    """The environment variables that make every Fast DDS participant use the profile at ``path``.

    ``FASTDDS_DEFAULT_PROFILES_FILE`` and ``ROS_AUTOMATIC_DISCOVERY_RANGE=SYSTEM_DEFAULT`` (rmw
    then adds no transport of its own; the profile's discovery reaches only the addresses it
    lists).
    """
    return {PROFILE_VARIABLE: str(Path(path).resolve()), RANGE_VARIABLE: "SYSTEM_DEFAULT"}


def _opted_out(env: MutableMapping[str, str]) -> bool:
    return env.get(OPT_OUT_VARIABLE, "").strip().lower() in ("0", "off", "false", "no")


def default_profile_path() -> Path:
    """Where :func:`default_dds_environment` keeps the loopback profile (content-addressed).

    ``$XDG_RUNTIME_DIR/flexarm`` if set, else ``<tmp>/flexarm-<uid>`` (mode 0700). The file name
    carries a hash of the content, so a running process never sees its profile change.
    """
    runtime = os.environ.get("XDG_RUNTIME_DIR")
    base = Path(runtime) / "flexarm" if runtime else Path(tempfile.gettempdir()) / (
        f"flexarm-{os.getuid()}")
    digest = hashlib.sha256(loopback_profile_xml().encode()).hexdigest()[:12]
    return base / f"fastdds-loopback-{digest}.xml"


def confinement_skipped_because(env: MutableMapping[str, str]) -> str | None:
    """Why :func:`default_dds_environment` leaves ``env`` alone (``None``: it confines)."""
    if _opted_out(env):
        return f"{OPT_OUT_VARIABLE}={env[OPT_OUT_VARIABLE]}"
    current = env.get(RANGE_VARIABLE) or DEFAULT_DISCOVERY_RANGE
    if current.strip().upper() != "LOCALHOST":
        return f"{RANGE_VARIABLE}={current}"
    rmw = env.get("RMW_IMPLEMENTATION", FASTRTPS_RMW) or FASTRTPS_RMW
    if rmw != FASTRTPS_RMW:
        return f"RMW_IMPLEMENTATION={rmw}"
    for name in USER_DDS_VARIABLES:
        if env.get(name) and not (name == PROFILE_VARIABLE and _is_ours(env[name])):
            return f"{name} is set"
    return None


def _is_ours(profile: str) -> bool:
    # a loopback profile of this module (inherited, e.g. by a child a runner started with the
    # range reset to LOCALHOST): not a setting of the user's
    return Path(profile).name.startswith("fastdds-loopback-")


def default_dds_environment(env: MutableMapping[str, str] | None = None) -> str:
    """Default the discovery range to LOCALHOST and confine Fast DDS to loopback, in ``env``.

    ``env`` (``os.environ`` by default) gets ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` when
    the range is unset. When the range is then LOCALHOST, the RMW is rmw_fastrtps_cpp and none
    of :data:`USER_DDS_VARIABLES` nor the opt-out ``FLEXARM_LOOPBACK_PROFILE=0`` is set, the
    loopback profile is written (:func:`default_profile_path`) and ``env`` gets
    :func:`profile_variables` of it: every socket of the participant binds 127.0.0.1. A child
    process inherits the two variables and so the same confinement. If the profile cannot be
    written, a warning goes to stderr and plain LOCALHOST stays.

    Returns
    -------
    str : the value of ``ROS_AUTOMATIC_DISCOVERY_RANGE`` afterwards (``SYSTEM_DEFAULT`` when
        confined).
    """
    if env is None:
        env = os.environ
    if not env.get(RANGE_VARIABLE):
        env[RANGE_VARIABLE] = DEFAULT_DISCOVERY_RANGE
    if confinement_skipped_because(env) is None:
        path = default_profile_path()
        try:
            path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
            if path.parent.stat().st_uid != os.getuid():
                raise PermissionError(f"{path.parent} belongs to another user")
            if not path.is_file() or path.read_text(encoding="utf-8") != loopback_profile_xml():
                write_profile(loopback_profile_xml(), path)
        except OSError as error:
            print(f"flexarm: warning: loopback profile not written ({error}); "
                  "DDS sockets bind 0.0.0.0 (discovery stays on loopback)", file=sys.stderr)
        else:
            env.update(profile_variables(path))
    return env[RANGE_VARIABLE]


def is_confined(env: MutableMapping[str, str] | None = None) -> bool:
    """Whether ``env`` (``os.environ``) uses a flexarm loopback profile made by this module."""
    env = os.environ if env is None else env
    return (env.get(RANGE_VARIABLE) == "SYSTEM_DEFAULT"
            and _is_ours(env.get(PROFILE_VARIABLE, "")))
