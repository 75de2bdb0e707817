"""A throw-away single-node SLURM (munge, slurmctld, slurmd; no accounting) in a temp folder.

Used by tests/test_slurm.py (``make test-slurm``) and by ``python tests/slurmkit.py up DIR`` for
trying the profile by hand. Every file (munge key and socket, state, logs) lives under one folder
and the daemons listen on free local ports. Only slurm.conf must sit at SLURM's default path
(/etc/slurm/slurm.conf): the executor's job step (snakemake-executor-plugin-slurm-jobstep 0.6.1)
drops SLURM_CONF from the environment of the ``srun`` inside each job. That file is written only
where none exists and removed again on stop; a foreign one is never touched.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

#: Where every SLURM command of the node, srun inside a job included, finds the configuration.
CONF = Path("/etc/slurm/slurm.conf")
MARK = "# Single-node test cluster written by tests/slurmkit.py, root="

#: Debian's packages that bring the daemons and the client commands.
PACKAGES = ("slurm-wlm", "munge")
DAEMONS = ("munged", "slurmctld", "slurmd")
CLIENTS = ("sinfo", "sbatch", "squeue", "scancel", "srun", "scontrol")


class SlurmUnavailable(RuntimeError):
    """SLURM could not be installed or started; the message says why and what to do."""


def _missing() -> list[str]:
    found = {n: shutil.which(n) or _sbin(n) for n in DAEMONS + CLIENTS}
    return [n for n, p in found.items() if not p]


def _sbin(name: str) -> str | None:
    """Daemons live in /usr/sbin, which a non-login root shell may lack on PATH."""
    p = Path("/usr/sbin") / name
    return str(p) if p.is_file() else None


def _exe(name: str) -> str:
    return shutil.which(name) or _sbin(name) or name


def ensure_installed() -> None:
    """Install Debian's SLURM and munge when missing (root with apt-get only), or explain."""
    if not _missing():
        return
    if os.geteuid() != 0 or not shutil.which("apt-get"):
        raise SlurmUnavailable(
            f"SLURM is not installed (missing: {', '.join(_missing())}). "
            f"Fix: as root, apt-get install {' '.join(PACKAGES)}"
        )
    env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
    for cmd in (["apt-get", "update", "-qq"],
                ["apt-get", "install", "-y", "-qq", "--no-install-recommends", *PACKAGES]):
        proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
        if proc.returncode:
            raise SlurmUnavailable(
                f"'{' '.join(cmd)}' failed ({proc.returncode}): {proc.stderr.strip()[-500:]}. "
                f"Fix: install {' '.join(PACKAGES)} by hand"
            )
    if _missing():
        raise SlurmUnavailable(f"still missing after apt-get: {', '.join(_missing())}")


def _free_ports(n: int) -> list[int]:
    """n distinct free TCP ports on the loopback interface."""
    socks = []
    try:
        for _ in range(n):
            s = socket.socket()
            s.bind(("127.0.0.1", 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def _node_memory_mb() -> int:
    """The node's memory as slurmd counts it (MemTotal), so the node is not drained as smaller."""
    for line in Path("/proc/meminfo").read_text().splitlines():
        if line.startswith("MemTotal:"):
            return int(line.split()[1]) // 1024
    return 4000


def slurm_conf(root: Path, host: str, ports: list[int], cpus: int, mem_mb: int) -> str:
    """slurm.conf of the single node: no accounting, linuxproc tracking, no task binding."""
    return f"""\
{MARK}{root}
ClusterName=lsftest
SlurmctldHost={host}(127.0.0.1)
SlurmctldPort={ports[0]}
SlurmdPort={ports[1]}
AuthType=auth/munge
CredType=cred/munge
AuthInfo=socket={root}/munge/munge.socket
SlurmUser=root
SlurmdUser=root
StateSaveLocation={root}/state
SlurmdSpoolDir={root}/spool
SlurmctldPidFile={root}/slurmctld.pid
SlurmdPidFile={root}/slurmd.pid
SlurmctldLogFile={root}/log/slurmctld.log
SlurmdLogFile={root}/log/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core_Memory
SchedulerType=sched/backfill
AccountingStorageType=accounting_storage/none
JobAcctGatherType=jobacct_gather/none
JobCompType=jobcomp/none
MpiDefault=none
ReturnToService=2
# squeue must still see a job for a while after it ends (the executor polls every 40 s or so)
MinJobAge=300
NodeName={host} NodeAddr=127.0.0.1 CPUs={cpus} RealMemory={mem_mb} State=UNKNOWN
PartitionName=test Nodes={host} Default=YES MaxTime=INFINITE State=UP
"""


@dataclass
class Cluster:
    """A running single-node SLURM; ``env`` is what a client (sbatch, snakemake) needs."""

    root: Path
    procs: dict[str, subprocess.Popen] = field(default_factory=dict)
    outputs: list = field(default_factory=list)

    @property
    def conf(self) -> Path:
        return CONF

    @property
    def env(self) -> dict[str, str]:
        """The caller's environment with /usr/sbin on PATH and no SLURM_CONF of another cluster."""
        path = os.environ.get("PATH", "/usr/bin:/bin")
        if "/usr/sbin" not in path.split(os.pathsep):
            path += os.pathsep + "/usr/sbin"
        env = {k: v for k, v in os.environ.items() if k != "SLURM_CONF"}
        return {**env, "PATH": path}

    def run(self, *cmd: str, timeout: float = 30) -> subprocess.CompletedProcess:
        """A client command against this cluster."""
        return subprocess.run([_exe(cmd[0]), *cmd[1:]], capture_output=True, text=True,
                              env=self.env, timeout=timeout)

    def logs(self, lines: int = 15) -> str:
        """The end of each daemon's log, for an error message."""
        out = []
        for name in ("munged", "slurmctld", "slurmd"):
            p = self.root / "log" / f"{name}.log"
            if p.is_file():
                tail = p.read_text(errors="replace").splitlines()[-lines:]
                out.append(f"--- {p}\n" + "\n".join(tail))
        return "\n".join(out)

    def node_state(self) -> str:
        proc = self.run("sinfo", "--noheader", "--Node", "--format=%t")
        return proc.stdout.strip() if proc.returncode == 0 else f"(sinfo: {proc.stderr.strip()})"

    def wait_idle(self, timeout: float = 90) -> None:
        """Until sinfo shows the node idle; a daemon that died or a timeout raises with logs."""
        deadline = time.monotonic() + timeout
        state = ""
        while time.monotonic() < deadline:
            for name, p in self.procs.items():
                if p.poll() is not None:
                    raise SlurmUnavailable(
                        f"{name} exited with {p.returncode} while starting.\n{self.logs()}")
            state = self.node_state()
            if state.rstrip("*") == "idle":
                return
            time.sleep(1)
        raise SlurmUnavailable(
            f"the node is not idle after {timeout:.0f} s (sinfo: {state!r}).\n{self.logs()}")

    def cancel_all(self, timeout: float = 60) -> None:
        """Cancel every job of this cluster and wait until none runs."""
        self.run("scancel", "--full", f"--user={os.getuid()}")
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            q = self.run("squeue", "--noheader", "--states=RUNNING,PENDING,COMPLETING")
            if q.returncode or not q.stdout.strip():
                return
            time.sleep(1)

    def stop(self) -> None:
        """Cancel jobs, then end the daemons this cluster started (by their own process ids)."""
        if "slurmctld" in self.procs and self.procs["slurmctld"].poll() is None:
            try:
                self.cancel_all()
            except subprocess.TimeoutExpired:
                pass
        for name in ("slurmd", "slurmctld", "munged"):
            p = self.procs.get(name)
            if p is None or p.poll() is not None:
                continue
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=10)
        self.procs.clear()
        for f in self.outputs:
            f.close()
        self.outputs.clear()
        if _ours(CONF) == str(self.root):
            CONF.unlink()


def _ours(conf: Path) -> str | None:
    """The root folder of the test cluster that wrote ``conf``, or None for any other file."""
    if not conf.is_file():
        return None
    first = conf.read_text(errors="replace").partition("\n")[0]
    return first.removeprefix(MARK) if first.startswith(MARK) else None


def check_conf(root: Path) -> None:
    """Refuse a slurm.conf at the default path that a real SLURM, or a live test cluster, owns."""
    other = _ours(CONF)
    if CONF.exists() and other is None:
        raise SlurmUnavailable(
            f"{CONF} exists and was not written by this test. Fix: run make test-slurm on a "
            "machine without its own SLURM configuration (it is never overwritten)")
    if other and other != str(root):
        pid = Path(other) / "slurmctld.pid"
        if pid.is_file() and Path(f"/proc/{pid.read_text().strip()}").exists():
            raise SlurmUnavailable(
                f"another test cluster (root {other}) is running. Fix: wait for it to end, "
                f"or stop it and remove {CONF}")


def start(root: Path, timeout: float = 90) -> Cluster:
    """Install if needed, write the munge key and slurm.conf under ``root``, start munged,
    slurmctld and slurmd in the foreground (children of this process), wait until the node is
    idle. Anything that fails stops what was started and raises SlurmUnavailable."""
    root = Path(root).resolve()
    check_conf(root)
    ensure_installed()
    for sub in ("munge", "state", "spool", "log"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    (root / "munge").chmod(0o700)
    key = root / "munge" / "munge.key"
    key.write_bytes(os.urandom(1024))
    key.chmod(0o400)
    host = socket.gethostname().split(".")[0]
    cpus = os.cpu_count() or 1
    text = slurm_conf(root, host, _free_ports(2), cpus, _node_memory_mb())
    (root / "slurm.conf").write_text(text)  # a copy beside the logs
    check_conf(root)
    CONF.parent.mkdir(parents=True, exist_ok=True)
    CONF.write_text(text)
    cluster = Cluster(root)
    commands = {
        "munged": [_exe("munged"), "--foreground", "--force", f"--key-file={key}",
                   f"--socket={root}/munge/munge.socket", f"--pid-file={root}/munge/munged.pid",
                   f"--log-file={root}/log/munged.log", f"--seed-file={root}/munge/munged.seed"],
        "slurmctld": [_exe("slurmctld"), "-D", "-i", "-f", str(cluster.conf)],
        "slurmd": [_exe("slurmd"), "-D", "-f", str(cluster.conf)],
    }
    try:
        for name, cmd in commands.items():
            log = (root / "log" / f"{name}.stderr").open("w")
            cluster.outputs.append(log)
            cluster.procs[name] = subprocess.Popen(
                cmd, stdout=log, stderr=subprocess.STDOUT, env=cluster.env,
                start_new_session=True)
            if name == "munged":
                _wait_for(root / "munge" / "munge.socket", cluster, timeout=20)
        cluster.wait_idle(timeout)
    except BaseException:
        cluster.stop()
        raise
    return cluster


def _wait_for(path: Path, cluster: Cluster, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while not path.exists():
        if time.monotonic() > deadline or any(p.poll() is not None for p in cluster.procs.values()):
            raise SlurmUnavailable(f"munged did not create {path}.\n{cluster.logs()}\n"
                                   + (cluster.root / "log" / "munged.stderr").read_text())
        time.sleep(0.2)


if __name__ == "__main__":
    # python tests/slurmkit.py up DIR   (stays in the foreground; Ctrl-C or SIGTERM stops it)
    if len(sys.argv) != 3 or sys.argv[1] != "up":
        sys.exit("usage: python tests/slurmkit.py up DIR")
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    try:
        c = start(Path(sys.argv[2]))
    except SlurmUnavailable as err:
        sys.exit(f"slurmkit: error: SLURM could not start: {err}")
    print(f"SLURM is up ({c.conf}); Ctrl-C stops it", flush=True)
    try:
        signal.pause()
    except KeyboardInterrupt:
        pass
    finally:
        c.stop()
