"""Our Ray and Zenoh traffic stays on loopback: no socket of ours has an address other than 127.0.0.1.

The sockets are read from ``/proc`` (Linux): every TCP and UDP socket of this process and of
every process it started (the session's Ray nodes, their raylets, GCS and workers), with its
local and remote address.
"""

import ipaddress
import os
import statistics
from pathlib import Path

import pytest

if not Path("/proc/net/tcp").exists():  # pragma: no cover - not Linux
    pytest.skip("reads sockets from /proc", allow_module_level=True)


def _descendants(root: int) -> set[int]:
    children: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        children.setdefault(int(fields[1]), []).append(int(stat.parent.name))
    out, todo = set(), [root]
    while todo:
        pid = todo.pop()
        out.add(pid)
        todo += children.get(pid, [])
    return out


def _inodes(pids: set[int]) -> dict[str, int]:
    found = {}
    for pid in pids:
        try:
            for fd in Path(f"/proc/{pid}/fd").iterdir():
                target = os.readlink(fd)
                if target.startswith("socket:["):
                    found[target[8:-1]] = pid
        except OSError:  # a process that ended meanwhile
            continue
    return found


def _address(hex_addr: str) -> str:
    host = hex_addr.split(":")[0]
    raw = bytes.fromhex(host)
    if len(raw) == 4:
        return str(ipaddress.IPv4Address(raw[::-1]))
    words = b"".join(raw[i : i + 4][::-1] for i in range(0, 16, 4))
    address = ipaddress.IPv6Address(words)
    return str(address.ipv4_mapped or address)


def _sockets(pids: set[int]) -> list[tuple[str, int, str, str, int]]:
    """(protocol, pid, local address, remote address, local port) of every inet socket the processes hold."""
    inodes = _inodes(pids)
    out = []
    for proto in ("tcp", "tcp6", "udp", "udp6"):
        path = Path(f"/proc/net/{proto}")
        if not path.exists():
            continue
        for line in path.read_text().splitlines()[1:]:
            f = line.split()
            if f[9] in inodes:
                out.append((proto, inodes[f[9]], _address(f[1]), _address(f[2]), int(f[1].split(":")[1], 16)))
    return out


UNSPECIFIED = {"0.0.0.0", "::"}  # a listener's (or an unconnected socket's) remote side, or "every interface"


def _loopback(address: str) -> bool:
    return ipaddress.ip_address(address).is_loopback


def test_the_sessions_ray_and_zenoh_sockets_connect_on_loopback_only(ray_driver, small_grasp_set):
    from cds_service.experiments.rig import SimRig
    from cds_service.parallel import mapper

    assert mapper()(statistics.fmean, [[1, 2], [3, 4], [5, 7]]) == [1.5, 3.5, 6.0]  # Ray's workers are up
    rig = SimRig(small_grasp_set)  # a service and a sim client on Zenoh, in this process
    try:
        rig.client.exchange()
        pids = _descendants(os.getpid())
        sockets = _sockets(pids)
        zenoh_port = int(rig.config.zenoh.listen[0].rsplit(":", 1)[1])
    finally:
        rig.close()
    assert len({pid for _, pid, *_ in sockets}) >= 3  # this process and Ray's node processes: the measure sees them
    connected = [s for s in sockets if s[3] not in UNSPECIFIED]
    assert connected and [s for s in connected if not (_loopback(s[2]) and _loopback(s[3]))] == []
    listening = [s for s in sockets if s[3] in UNSPECIFIED and s[0].startswith("tcp")]
    assert any(_loopback(s[2]) for s in listening)  # Ray's GCS, raylets, workers; the Zenoh service
    # What Ray 2.60 still opens on every interface (docs/sweeps.md, "Ray on loopback"): listeners of
    # its own processes (and of this driver's Ray core worker), never one of Zenoh's.
    wide = [s for s in listening if not _loopback(s[2])]
    assert all(s[2] in UNSPECIFIED for s in wide)
    assert all(pid == os.getpid() or "ray" in _cmdline(pid) for _, pid, *_ in wide), wide
    assert zenoh_port not in _ports(wide)
    assert any(s[4] == zenoh_port and s[2] == "127.0.0.1" for s in listening)  # the service listens on loopback


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_text().replace("\0", " ")
    except OSError:
        return ""


def _ports(sockets) -> set[int]:
    return {s[4] for s in sockets}
