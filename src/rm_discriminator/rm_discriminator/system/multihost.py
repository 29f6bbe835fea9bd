"""Runs on several hosts: the host rendezvous, heartbeats, the learners' rendezvous environment, torchrun's variables.

A multi-host run is started on every host with the same command except ``--node-rank`` (torchrun's vocabulary:
``--nnodes``, ``--node-rank``, ``--master-addr``, ``--master-port``; under ``torchrun`` they are read from its
environment). Host ``r`` runs the workers ``r * learners .. (r + 1) * learners - 1``: each worker is a simulator,
a policy and a learner on that host's own ROS domain, so the lockstep traffic stays on the host; only the learners'
gradient all-reduce crosses the network (``gloo`` on CPU, ``nccl`` on CUDA).

Host 0's orchestrator hosts a ``torch.distributed.TCPStore`` on ``master_addr:master_port`` (the agent store, as
under torchrun); every orchestrator registers itself there, waits for the others (``rendezvous_timeout_s``) and
then increments a heartbeat counter every second. The learners join the same store as clients
(``TORCHELASTIC_USE_AGENT_STORE=True``), so one port is all a multi-host run needs. An orchestrator that stops
writes why under its own key; a host whose heartbeat stops for ``host_timeout_s`` (or whose learner dies) makes
every other host stop with one line naming it. Nothing is unpickled: the store holds JSON and counters.

Files: host 0 writes the run's metrics, status and checkpoints in the run folder as on one host; host ``r > 0``
keeps its own orchestrator files and its workers' resume state in ``<run folder>/node<r>/`` (so the same ``--out``
works on a shared file system), and ``--resume <run folder> --node-rank r`` continues it. At start-up the learners
agree on the newest checkpoint iteration that all of them hold (``distributed.common_iteration``).
"""

from __future__ import annotations

import datetime
import fcntl
import ipaddress
import json
import os
import socket
import struct
import threading
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from rm_msgs_py import run_folder
from rm_msgs_py.errors import ConfigError

__all__ = [
    "HostGroup",
    "HostLost",
    "RESUME_OVERRIDES",
    "discovery_range",
    "host_run_dir",
    "learner_env",
    "local_interface",
    "torchrun_values",
]

RESUME_OVERRIDES = ("node_rank", "master_addr", "master_port", "rendezvous_timeout_s", "host_timeout_s",
                    "collective_timeout_s", "ros_discovery")  # fmt: skip
"""Multi-host settings a resumed run takes from the command line (a new allocation may change the addresses)."""

HEARTBEAT_S = 1.0
"""Seconds between two heartbeats of an orchestrator."""
DIAGNOSE_S = 10.0
"""After a local learner died: seconds to look for the host that caused it (a stop note or a silent heartbeat)."""
_PREFIX = "rm_hosts/"


class HostLost(RuntimeError):
    """A host is missing (did not join, stopped answering, or stopped): the text is the one line to print."""


def host_run_dir(out: Path, node_rank: int) -> Path:
    """This host's run folder: ``out`` on host 0, ``out/node<r>`` on host ``r`` (also accepted given directly)."""
    node_rank = int(node_rank)
    mine = run_folder.host_dir(out, node_rank)
    if node_rank == 0 or (out.name == mine.name and (out / run_folder.RUN_CONFIG).is_file()):
        return out
    return mine


def torchrun_values(environ: Mapping[str, str]) -> dict[str, Any]:
    """nnodes / node_rank / master_addr / master_port from torchrun's environment (empty when not under torchrun).

    Run as ``torchrun --nnodes N --nproc-per-node 1 --node-rank R --master-addr A --master-port P run_system.py``:
    each torchrun worker is one host's orchestrator (GROUP_RANK = node rank, WORLD_SIZE / LOCAL_WORLD_SIZE hosts).
    """
    if "TORCHELASTIC_RUN_ID" not in environ or "GROUP_RANK" not in environ:
        return {}
    local = int(environ.get("LOCAL_WORLD_SIZE", "1"))
    if local != 1:
        raise ConfigError(
            f"invalid torchrun --nproc-per-node {local}: expected 1 (run_system.py starts the host's learners "
            "itself; use --learners N for N learners per host)"
        )
    return {
        "nnodes": int(environ["WORLD_SIZE"]),
        "node_rank": int(environ["GROUP_RANK"]),
        "master_addr": environ["MASTER_ADDR"],
        "master_port": int(environ["MASTER_PORT"]),
    }


def discovery_range(ros_discovery: str) -> str:
    """``ROS_AUTOMATIC_DISCOVERY_RANGE`` for the run config's ``ros_discovery`` (localhost or subnet)."""
    return {"localhost": "LOCALHOST", "subnet": "SUBNET"}[ros_discovery]


def is_loopback(addr: str) -> bool:
    """True for 127.0.0.0/8, ::1 and 'localhost' (not reachable from another host)."""
    if addr == "localhost":
        return True
    try:
        return ipaddress.ip_address(addr).is_loopback
    except ValueError:
        return False


def local_interface(master_addr: str, port: int) -> tuple[str | None, str]:
    """``(interface name, local address)`` this host uses to reach ``master_addr`` (no packet is sent).

    The learners' backends bind to that interface (``GLOO_SOCKET_IFNAME`` / ``NCCL_SOCKET_IFNAME``), which is the
    one the other hosts can reach; the default, the address of the host name, is often a loopback one.
    """
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.connect((master_addr, port))
            addr = s.getsockname()[0]
    except OSError as exc:
        raise HostLost(
            f"rendezvous failed: no route to the master host {master_addr}:{port} (node 0) from this host: {exc}; "
            "check --master-addr and the network"
        ) from None
    for _index, name in socket.if_nameindex():
        try:
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                packed = fcntl.ioctl(
                    s.fileno(), 0x8915, struct.pack("256s", name.encode()[:15])
                )  # SIOCGIFADDR
        except OSError:
            continue
        if socket.inet_ntoa(packed[20:24]) == addr:
            return name, addr
    return None, addr


def learner_env(run: Any, worker: int, local_port: int, ifname: str | None) -> dict[str, str]:
    """The ``torch.distributed`` environment of worker ``worker``'s learner (env:// rendezvous).

    One host: rank 0 hosts the store on ``127.0.0.1:local_port``. Several hosts: every learner is a client of the
    store of host 0's orchestrator (torchrun's agent store), bound to the interface that reaches host 0.
    """
    env = {"RANK": str(worker), "WORLD_SIZE": str(run.world_size)}
    if run.nnodes == 1:
        env.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(local_port))
        return env
    env.update(
        MASTER_ADDR=run.master_addr, MASTER_PORT=str(run.master_port), TORCHELASTIC_USE_AGENT_STORE="True"
    )
    if ifname:
        env.setdefault("GLOO_SOCKET_IFNAME", os.environ.get("GLOO_SOCKET_IFNAME", ifname))
        env.setdefault("NCCL_SOCKET_IFNAME", os.environ.get("NCCL_SOCKET_IFNAME", ifname))
    return env


class HostGroup:
    """This host's membership of a multi-host run: rendezvous, heartbeat, and who is missing when one is."""

    def __init__(self, run: Any) -> None:
        self.run = run
        self.rank = int(run.node_rank)
        self.nnodes = int(run.nnodes)
        self.ifname, self.addr = local_interface(run.master_addr, run.master_port)
        self.store = None
        self.hosts: dict[int, str] = {}
        self._beats: dict[int, tuple[int, float]] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._last_check = 0.0

    # ------------------------------------------------------------------ rendezvous
    def join(self) -> None:
        """Connect (host 0: serve) the store, register, wait for every host; raises HostLost naming the missing."""
        from torch.distributed import TCPStore

        run = self.run
        where = f"{run.master_addr}:{run.master_port}"
        timeout = datetime.timedelta(seconds=run.rendezvous_timeout_s)
        use_agent = os.environ.get("TORCHELASTIC_USE_AGENT_STORE") == "True"  # torchrun's agent serves it
        try:
            self.store = TCPStore(
                run.master_addr,
                int(run.master_port),
                None,
                self.rank == 0 and not use_agent,
                timeout,
                wait_for_workers=False,
            )
        except Exception as exc:  # noqa: BLE001 - DistStoreError, RuntimeError, OSError alike
            if self.rank == 0:
                raise HostLost(
                    f"rendezvous failed: this host (node 0) cannot serve the rendezvous on {where}: "
                    f"{_short(exc)}; choose a free --master-port"
                ) from None
            raise HostLost(
                f"rendezvous failed: the master host {where} (node 0) did not answer within "
                f"{run.rendezvous_timeout_s:g} s; start run_system.py with --node-rank 0 there (same flags), or "
                "check --master-addr/--master-port and the network"
            ) from None
        me = json.dumps({"host": socket.gethostname(), "addr": self.addr, "pid": os.getpid()})
        self.store.set(self._key("node", self.rank), me)
        keys = [self._key("node", r) for r in range(self.nnodes)]
        deadline = time.monotonic() + run.rendezvous_timeout_s
        while True:
            missing = [r for r, k in enumerate(keys) if not self._has(k)]
            if not missing:
                break
            if time.monotonic() > deadline:
                names = ", ".join(f"node {r}" for r in missing)
                raise HostLost(
                    f"rendezvous failed: {names} of {self.nnodes} did not join {where} within "
                    f"{run.rendezvous_timeout_s:g} s; start run_system.py with --node-rank {missing[0]} on that "
                    "host (same flags), or check its network"
                )
            time.sleep(0.2)
        for r, k in enumerate(keys):
            info = json.loads(self.store.get(k).decode())
            self.hosts[r] = f"{info['host']}, {info['addr']}"
        now = time.monotonic()
        self._beats = {r: (-1, now) for r in range(self.nnodes) if r != self.rank}
        self._thread = threading.Thread(target=self._heartbeat, name="host-heartbeat", daemon=True)
        self._thread.start()

    def describe(self, rank: int) -> str:
        """``node 1 of 2 (hostname, 10.0.0.2)``."""
        where = self.hosts.get(rank)
        return f"node {rank} of {self.nnodes}" + (f" ({where})" if where else "")

    # ------------------------------------------------------------------ liveness
    def _key(self, kind: str, rank: int) -> str:
        return f"{_PREFIX}{kind}{rank}"

    def _has(self, key: str) -> bool:
        return bool(self.store.check([key]))

    def _heartbeat(self) -> None:
        while not self._stop.wait(HEARTBEAT_S):
            try:
                self.store.add(self._key("beat", self.rank), 1)
            except Exception:  # noqa: BLE001 - the store is gone: check() reports it
                return

    def _missing(self, stale_s: float) -> str | None:
        """The one line naming a stopped or silent host, or None. Raises nothing."""
        now = time.monotonic()
        try:
            for r in self._beats:
                if self._has(self._key("stop", r)):
                    why = self.store.get(self._key("stop", r)).decode()
                    return f"{self.describe(r)} stopped ({why})"
            for r, (value, since) in list(self._beats.items()):
                if self._has(self._key("done", r)):
                    continue  # finished its share of the run: silence is expected
                beat = int(self.store.add(self._key("beat", r), 0))
                if beat != value:
                    self._beats[r] = (beat, now)
                elif now - since > stale_s:
                    return f"{self.describe(r)} stopped answering (no heartbeat for {now - since:.0f} s)"
        except Exception:  # noqa: BLE001 - the store lives in host 0's orchestrator
            if self.rank != 0:
                return f"{self.describe(0)} is unreachable (its rendezvous on {self.run.master_addr}:" \
                       f"{self.run.master_port} closed)"  # fmt: skip
            raise
        return None

    def check(self, dead_learner: str | None = None) -> None:
        """Raise HostLost when another host stopped, went silent for host_timeout_s, or (``dead_learner``: a local
        learner died) to name the host that caused the death, else this host."""
        now = time.monotonic()
        if dead_learner is None and now - self._last_check < HEARTBEAT_S:
            return
        self._last_check = now
        line = self._missing(self.run.host_timeout_s)
        if line is None and dead_learner is not None:
            deadline = now + min(DIAGNOSE_S, self.run.host_timeout_s)
            while line is None and time.monotonic() < deadline:
                time.sleep(0.5)
                line = self._missing(min(3 * HEARTBEAT_S + 1.0, self.run.host_timeout_s))
            if line is None:
                self.note_stop(f"{dead_learner} died")
                line = f"{self.describe(self.rank)}, this host: {dead_learner} died"
        if line is not None:
            raise HostLost(
                f"host lost: {line}; this host stops too. The checkpoints written so far are kept: when every host "
                f"can run again, continue with the same command plus --resume <run folder> on every host"
            )

    def note_stop(self, why: str) -> None:
        """Tell the other hosts why this host stops (they stop too, naming it)."""
        try:
            if not self._has(self._key("stop", self.rank)):
                self.store.set(self._key("stop", self.rank), why)
        except Exception:  # noqa: BLE001 - nobody left to tell
            pass

    def finish(self, done: bool) -> None:
        """End of this host's run. Host 0 keeps the store open until every host has finished or stopped (at most
        host_timeout_s), so that a host still writing its final checkpoint does not see host 0 vanish."""
        if done:
            try:
                self.store.set(self._key("done", self.rank), "1")
            except Exception:  # noqa: BLE001
                pass
        if (
            done and self.rank == 0 and self.store is not None
        ):  # a host that stops early has nobody to wait for
            deadline = time.monotonic() + self.run.host_timeout_s
            others = [r for r in range(self.nnodes) if r != 0]
            while time.monotonic() < deadline:
                try:
                    if all(
                        self._has(self._key("done", r)) or self._has(self._key("stop", r)) for r in others
                    ):
                        break
                    if self._missing(3 * HEARTBEAT_S + 1.0) is not None:
                        break
                except Exception:  # noqa: BLE001
                    break
                time.sleep(0.5)
        self.close()

    def close(self) -> None:
        """Stop the heartbeat and close the store now: a store call still running in a thread when the
        interpreter exits aborts the process ("terminate called without an active exception")."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=HEARTBEAT_S + self.run.host_timeout_s)
            self._thread = None
        self.store = None


def _short(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


def node_folder_note(run_dir: Path, node_rank: int) -> str:
    """The line printed at start-up about where this host's files go."""
    if node_rank == 0:
        return f"run_system: host node 0 writes the run's metrics, status and checkpoints in {run_dir}"
    return f"run_system: host node {node_rank} keeps its workers' files in {run_dir}"
