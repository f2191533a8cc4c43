"""A real single-node Slurm cluster that a test starts and stops itself.

Not a test file: the Slurm tests (tests/test_slurm_cluster.py, and anything that tests a Slurm
executor) use it as

    from tests.slurm_cluster import single_node_slurm

    with single_node_slurm(tmp_path) as cluster:
        job = cluster.submit("--array=0-2", "--wrap", "echo $SLURM_ARRAY_TASK_ID > out.$SLURM_ARRAY_TASK_ID")
        cluster.wait_for_jobs([job], timeout=30)

What it does, in order:

* installs Debian's ``slurm-wlm`` and ``munge`` with apt-get when ``sbatch``/``slurmctld`` are
  missing and we are root; when they are missing and it cannot install them it raises
  RuntimeError (a test that needs Slurm fails, it never skips);
* authentication: reuses a munged that already answers on the default socket (``munge -n |
  unmunge``); otherwise starts its own ``munged --foreground --force`` with its own key, socket,
  log, pid and seed files under ``workdir/munge`` and points Slurm at that socket
  (``AuthInfo=socket=...``), so /etc is never touched and a system munged is never disturbed;
* writes ``workdir/slurm.conf``: ClusterName, SlurmctldHost and one node named after the short
  hostname (CPUs and RealMemory from ``slurmd -C``, so the node never drains for "low
  memory/cpus"), partition ``debug`` (Default, MaxTime=INFINITE), every state/spool/log/pid file
  under ``workdir``, proctrack/linuxproc + task/none + select/cons_tres (CR_Core: memory is not a
  consumable, so jobs never wait for memory), no accounting, JobRequeue=1, small KillWait and
  timeouts, and free SlurmctldPort/SlurmdPort so it coexists with another such cluster or a
  system Slurm;
* starts ``slurmctld -D`` and ``slurmd -D`` as child processes it owns (``SLURM_CONF`` names the
  config) and waits until ``sinfo`` says the node is idle (else raises with the daemons' logs);
* on exit: scancels every job still in the queue, waits for them to leave it, stops slurmd and
  slurmctld (and munged only if it started it), and kills any slurmstepd or job process of this
  cluster that outlived them.

The object it yields (``SlurmCluster``):

* ``env``: os.environ + SLURM_CONF; ``conf``: slurm.conf's path; ``partition`` ("debug");
  ``node`` (the short hostname); ``workdir``; ``procs``: the daemons it started, by name;
* ``run(*cmd, check=True)``: a Slurm command with ``env``, in ``workdir``, text output captured;
* ``submit(*sbatch_args) -> str``: ``sbatch --parsable``, the job id (an array's master id);
* ``jobs() -> list[JobRow]``: ``squeue --array`` rows (job_id, array_task_id, state, name,
  unique_id); ``wait_for_jobs(ids, timeout)``: until none of them is in the queue;
* ``wait_idle(timeout)``, ``node_state()``, ``cancel_all()``, ``logs()`` (daemon log tails).

Requeue works: ``sbatch --requeue`` then ``scontrol requeue <id>`` kills the running job and runs
it again under the same id (SLURM_RESTART_COUNT=1), but only once its job credential has expired:
Slurm holds a requeued job (Reason=BeginTime) for AuthInfo's ``cred_expire`` + 1 s, 121 s by
default.  The helper sets ``cred_expire=10`` (Slurm refuses less than 5), so the rerun starts
about 11 s after the requeue; ``sched_interval=1`` makes the scheduler notice at once.

Every Slurm command must run with ``cluster.env`` (os.environ + SLURM_CONF); ``cluster.run``
does that.  There is no slurmdbd, so ``sacct`` does not work: watch jobs with ``squeue``
(``cluster.jobs()``, ``cluster.wait_for_jobs()``) and the files the jobs write.

GPUs (``gpus=N``): there is no GPU here.  With the default ``gpus=0`` the cluster has no gres at
all, and ``sbatch --gres=gpu:1`` (or ``--gpus=1``) is rejected at submission (sbatch exits 1:
"Invalid generic resource (gres) specification"); it does not sit pending.  ``gpus=N`` declares
N *fake* GPUs: ``GresTypes=gpu``, ``Gres=gpu:N`` on the node, and a gres.conf next to slurm.conf
with ``Name=gpu File=workdir/fake-gpu/nvidia[0-N-1]``, each a symlink to /dev/null (slurmd wants
a character device; a plain file is still counted but logged as an error and no
CUDA_VISIBLE_DEVICES is set; ``Count=N`` without a File leaves the node INVAL, "gres/gpu count
reported lower than configured").  Then ``--gres=gpu:k`` (k <= N) is scheduled and runs with
CUDA_VISIBLE_DEVICES / SLURM_JOB_GPUS set, a job waits PENDING (Resources) while the fake GPUs are
taken, and k > N is rejected at submission ("Requested node configuration is not available").
Nothing real is behind them: this tests an executor's gres handling, not GPU code.
"""

from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import os
import shutil
import signal
import socket
import subprocess
import tempfile
import time
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import NamedTuple

from common.runtime import free_port

PARTITION = "debug"
_DEB_PACKAGES = ("slurm-wlm", "munge")


class JobRow(NamedTuple):
    """One ``squeue -r`` row: an array is one row per task."""

    job_id: str  # the id sbatch printed (an array's master id)
    array_task_id: str | None  # None when the job is no array
    state: str  # PENDING, RUNNING, COMPLETING, ...
    name: str
    unique_id: str  # this task's own job id (== job_id when no array)


# ----------------------------------------------------------------------------------------------
# installation and munge


def _have_slurm() -> bool:
    return all(shutil.which(p) or shutil.which(p, path="/usr/sbin:/sbin") for p in ("sbatch", "slurmctld", "slurmd"))


def _exe(name: str) -> str:
    """A Slurm/munge executable, also from /usr/sbin when that is not on PATH."""
    path = shutil.which(name) or shutil.which(name, path="/usr/sbin:/sbin:/usr/bin")
    if not path:
        raise RuntimeError(f"{name} not found after installing {' '.join(_DEB_PACKAGES)}")
    return path


def ensure_installed() -> None:
    """Install slurm-wlm and munge with apt-get when missing; RuntimeError when that cannot be done."""
    if _have_slurm() and (shutil.which("munged") or shutil.which("munged", path="/usr/sbin:/sbin")):
        return
    apt = shutil.which("apt-get")
    if os.geteuid() != 0 or apt is None:
        raise RuntimeError(
            "Slurm is not installed (sbatch/slurmctld/slurmd/munged missing) and it cannot be installed here "
            f"({'not root' if os.geteuid() != 0 else 'no apt-get'}); install: apt-get install {' '.join(_DEB_PACKAGES)}"
        )
    env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
    # wait for the dpkg lock rather than fail when another install runs (another test, CI's own)
    cmd = [apt, "install", "-y", "-q", "--no-install-recommends", "-o", "DPkg::Lock::Timeout=300", *_DEB_PACKAGES]
    res = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if res.returncode != 0:  # a stale package index: refresh once and retry
        subprocess.run([apt, "update", "-q"], env=env, capture_output=True, text=True)
        res = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if res.returncode != 0 or not _have_slurm():
        raise RuntimeError(f"apt-get install {' '.join(_DEB_PACKAGES)} failed:\n{res.stdout[-3000:]}\n{res.stderr[-3000:]}")


def _munge_works(socket_path: str | None) -> bool:
    munge, unmunge = shutil.which("munge"), shutil.which("unmunge")
    if not munge or not unmunge:
        return False
    sock = ["--socket", socket_path] if socket_path else []
    try:
        cred = subprocess.run([munge, "-n", *sock], capture_output=True, timeout=5)
        if cred.returncode != 0:
            return False
        back = subprocess.run([unmunge, *sock], input=cred.stdout, capture_output=True, timeout=5)
        return back.returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False


# ----------------------------------------------------------------------------------------------
# the cluster


def _hardware() -> dict[str, str]:
    """``slurmd -C``'s NodeName line as a map (CPUs, Boards, SocketsPerBoard, ..., RealMemory)."""
    res = subprocess.run([_exe("slurmd"), "-C"], capture_output=True, text=True, timeout=30)
    line = next((ln for ln in res.stdout.splitlines() if ln.startswith("NodeName=")), "")
    return dict(w.split("=", 1) for w in line.split() if "=" in w)


def _short_hostname() -> str:
    return socket.gethostname().split(".")[0]


def _die_with_parent() -> None:
    """In a daemon before exec: SIGTERM when the process that started it dies (Linux's
    PR_SET_PDEATHSIG), so a test runner killed outright (SIGKILL, an uncaught SIGTERM) leaves no
    slurmctld/slurmd/munged behind.  Start the cluster from a thread that lives as long as it
    (the main thread, as fixtures do): the signal follows the starting thread."""
    with contextlib.suppress(Exception):
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # 1 = PR_SET_PDEATHSIG


def _stop(proc: subprocess.Popen | None, grace: float = 10.0) -> None:
    if proc is None or proc.poll() is not None:
        return
    proc.terminate()
    try:
        proc.wait(grace)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(5)


def _leftovers(conf: Path) -> list[int]:
    """What a cluster left running after its daemons stopped: slurmstepd and job processes.

    slurmstepd and the jobs it starts each call setsid(), so they are in no session or process
    group of ours; they are recognised by their environment, which names this cluster's
    SLURM_CONF (slurmd passes its own environment on; a job gets its submitter's, ``cluster.env``)
    and, for job processes, holds SLURM_JOB_ID.
    """
    mark = f"SLURM_CONF={conf}".encode()
    pids = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            stat = (entry / "stat").read_text()
            if stat[stat.rindex(")") + 2] == "Z":  # already dead, waiting to be reaped
                continue
            env = (entry / "environ").read_bytes().split(b"\0")
            comm = (entry / "comm").read_text().strip()
        except (OSError, ValueError, IndexError):
            continue
        if mark in env and (comm == "slurmstepd" or any(v.startswith(b"SLURM_JOB_ID=") for v in env)):
            pids.append(int(entry.name))
    return pids


@dataclasses.dataclass
class SlurmCluster:
    workdir: Path
    conf: Path
    env: dict[str, str]
    node: str
    partition: str = PARTITION
    gpus: int = 0
    # the daemons it started: slurmctld, slurmd, and munged unless one was running already
    procs: dict[str, subprocess.Popen] = dataclasses.field(default_factory=dict)

    # -- commands ------------------------------------------------------------------------------
    def run(self, *cmd: str, check: bool = True, timeout: float = 60) -> subprocess.CompletedProcess:
        """Run a Slurm command against this cluster (its env): text output captured, check=True.

        It runs in ``workdir``, so a job submitted without --chdir/--output works and writes its
        slurm-<id>.out there, not in the caller's directory.
        """
        res = subprocess.run(list(cmd), env=self.env, cwd=self.workdir, capture_output=True, text=True, timeout=timeout)
        if check and res.returncode != 0:
            err = subprocess.CalledProcessError(res.returncode, res.args, res.stdout, res.stderr)
            if hasattr(err, "add_note"):  # Python >= 3.11: pytest shows what the command said
                err.add_note(f"stderr: {res.stderr.strip()}\nstdout: {res.stdout.strip()}")
            raise err
        return res

    def submit(self, *sbatch_args: str) -> str:
        """``sbatch --parsable <args>`` on the default partition; the job id (an array's master id)."""
        out = self.run("sbatch", "--parsable", f"--partition={self.partition}", *sbatch_args).stdout.strip()
        return out.split(";")[0]

    def jobs(self) -> list[JobRow]:
        """Every job in the queue (pending, running, completing), one row per array task."""
        out = self.run("squeue", "--noheader", "--array", "--format=%F|%K|%T|%A|%j").stdout
        rows = []
        for line in out.splitlines():
            parts = line.strip().split("|", 4)
            if len(parts) != 5:
                continue
            job, task, state, unique, name = parts
            rows.append(JobRow(job, None if task in ("N/A", "") else task, state, name, unique))
        return rows

    def wait_for_jobs(self, job_ids: Iterable[str | int], timeout: float = 60) -> None:
        """Wait until none of ``job_ids`` (sbatch's ids, or an array task's own id) is in the queue."""
        ids = {str(j) for j in job_ids}
        deadline = time.monotonic() + timeout
        while True:
            left = [r for r in self.jobs() if r.job_id in ids or r.unique_id in ids]
            if not left:
                return
            if time.monotonic() > deadline:
                raise TimeoutError(f"jobs still queued after {timeout:.0f}s: {left}\n{self.logs()}")
            time.sleep(0.25)

    def node_state(self) -> str:
        res = self.run("sinfo", "--noheader", "--Node", f"--nodes={self.node}", "--format=%T", check=False, timeout=15)
        return res.stdout.strip().lower() if res.returncode == 0 else ""

    def wait_idle(self, timeout: float = 60) -> None:
        """Wait until the node is idle (every job gone, slurmd registered)."""
        deadline = time.monotonic() + timeout
        while True:
            state = self.node_state()
            if state == "idle":
                return
            dead = [f"{n} exited with {p.returncode}" for n, p in self.procs.items() if p.poll() is not None]
            if dead or time.monotonic() > deadline:
                why = ", ".join(dead) or f"node state {state!r} after {timeout:.0f}s"
                raise RuntimeError(f"Slurm node {self.node} is not idle: {why}\n{self.logs()}")
            time.sleep(0.25)

    def logs(self, tail: int = 40) -> str:
        """The last lines of every daemon log under workdir, for error messages."""
        out = []
        paths = sorted(self.workdir.glob("log/*.log")) + sorted(self.workdir.glob("munge/*.log"))
        # a daemon's stderr (log/<name>.out) repeats its log; it matters when it died before opening it
        paths += [p for p in sorted(self.workdir.glob("log/*.out")) if not p.with_suffix(".log").exists()]
        for path in paths:
            lines = path.read_text(errors="replace").splitlines()[-tail:]
            out.append(f"--- {path.name}\n" + "\n".join(lines))
        return "\n".join(out)

    # -- teardown ------------------------------------------------------------------------------
    def cancel_all(self, timeout: float = 30) -> None:
        ids = sorted({r.job_id for r in self.jobs()})
        if ids:
            self.run("scancel", *ids, check=False)
            with contextlib.suppress(TimeoutError):
                self.wait_for_jobs(ids, timeout)


def _write_conf(
    workdir: Path, node: str, ctld_port: int, slurmd_port: int, munge_socket: str | None, gpus: int, cred_expire: int
) -> Path:
    hw = _hardware()
    user = "root" if os.geteuid() == 0 else os.environ.get("USER") or str(os.geteuid())
    for sub in ("state", "spool", "log", "run"):  # a fresh cluster: nothing from an earlier run here
        shutil.rmtree(workdir / sub, ignore_errors=True)
        (workdir / sub).mkdir(parents=True)
    topo = " ".join(f"{k}={hw[k]}" for k in ("CPUs", "Boards", "SocketsPerBoard", "CoresPerSocket", "ThreadsPerCore") if k in hw)
    if not topo:
        topo = f"CPUs={os.cpu_count() or 1}"
    mem = f" RealMemory={hw['RealMemory']}" if hw.get("RealMemory", "").isdigit() else ""
    gres = f" Gres=gpu:{gpus}" if gpus else ""
    lines = [
        f"ClusterName=test{ctld_port}",
        f"SlurmctldHost={node}(127.0.0.1)",
        f"SlurmctldPort={ctld_port}",
        f"SlurmdPort={slurmd_port}",
        f"SlurmUser={user}",
        "AuthType=auth/munge",
        "CredType=cred/munge",
        # cred_expire also is how long a requeued job waits before it may start again (default 120 s)
        "AuthInfo=" + ",".join([f"cred_expire={cred_expire}", *([f"socket={munge_socket}"] if munge_socket else [])]),
        f"StateSaveLocation={workdir / 'state'}",
        f"SlurmdSpoolDir={workdir / 'spool'}",
        f"SlurmctldLogFile={workdir / 'log' / 'slurmctld.log'}",
        f"SlurmdLogFile={workdir / 'log' / 'slurmd.log'}",
        f"SlurmctldPidFile={workdir / 'run' / 'slurmctld.pid'}",
        f"SlurmdPidFile={workdir / 'run' / 'slurmd.pid'}",
        "SlurmctldDebug=info",
        "SlurmdDebug=info",
        "ProctrackType=proctrack/linuxproc",
        "TaskPlugin=task/none",
        "SelectType=select/cons_tres",
        "SelectTypeParameters=CR_Core",
        "SchedulerType=sched/backfill",
        "SchedulerParameters=bf_interval=1,sched_interval=1",
        "MpiDefault=none",
        f"MailProg={shutil.which('true') or '/bin/true'}",  # no mail; silences "MailProg is invalid"
        "JobRequeue=1",
        "ReturnToService=2",
        "KillWait=2",
        "MessageTimeout=10",
        "SlurmdTimeout=60",
        "InactiveLimit=0",
        "MinJobAge=60",
        "JobAcctGatherType=jobacct_gather/none",
        "AccountingStorageType=accounting_storage/none",
        "JobCompType=jobcomp/none",
        *(["GresTypes=gpu"] if gpus else []),
        f"NodeName={node} NodeAddr=127.0.0.1 {topo}{mem}{gres} State=UNKNOWN",
        f"PartitionName={PARTITION} Nodes={node} Default=YES MaxTime=INFINITE State=UP",
    ]
    conf = workdir / "slurm.conf"
    conf.write_text("\n".join(lines) + "\n")
    if gpus:  # fake GPUs: a count, no device file (gres.conf sits next to slurm.conf)
        fake = workdir / "fake-gpu"
        fake.mkdir(exist_ok=True)
        for i in range(gpus):  # device files must be character devices: links to /dev/null
            link = fake / f"nvidia{i}"
            if not link.is_symlink():
                link.symlink_to(os.devnull)
        (workdir / "gres.conf").write_text(f"NodeName={node} Name=gpu File={fake}/nvidia[0-{gpus - 1}]\n")
    return conf


def _start_munged(workdir: Path, stack: contextlib.ExitStack) -> tuple[str, subprocess.Popen]:
    """Our own munged (own key, socket, files): its socket path and process."""
    mdir = workdir / "munge"
    mdir.mkdir(parents=True, exist_ok=True)
    os.chmod(mdir, 0o700)
    sock_dir = mdir
    if len(str(mdir / "munge.socket")) > 100:  # AF_UNIX paths are limited to 108 bytes
        sock_dir = Path(tempfile.mkdtemp(prefix="munge-"))
        stack.callback(shutil.rmtree, sock_dir, True)
    sock = str(sock_dir / "munge.socket")
    key = mdir / "munge.key"
    if not key.exists():
        key.write_bytes(os.urandom(1024))
    os.chmod(key, 0o600)
    cmd = [
        _exe("munged"), "--foreground", "--force", f"--socket={sock}", f"--key-file={key}",
        f"--log-file={mdir / 'munged.log'}", f"--pid-file={mdir / 'munged.pid'}", f"--seed-file={mdir / 'munged.seed'}",
    ]  # fmt: skip
    log = open(mdir / "munged.out", "w")
    stack.callback(log.close)
    proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, start_new_session=True, preexec_fn=_die_with_parent)
    stack.callback(_stop, proc)
    deadline = time.monotonic() + 15
    while not _munge_works(sock):
        if proc.poll() is not None or time.monotonic() > deadline:
            text = (mdir / "munged.out").read_text(errors="replace")
            with contextlib.suppress(OSError):
                text += (mdir / "munged.log").read_text(errors="replace")
            raise RuntimeError(f"munged did not come up (rc={proc.poll()}):\n{text[-3000:]}")
        time.sleep(0.1)
    return sock, proc


@contextlib.contextmanager
def single_node_slurm(workdir: Path, gpus: int = 0, cred_expire: int = 10, timeout: float = 60) -> Iterator[SlurmCluster]:
    """A running single-node Slurm under ``workdir``; see the module docstring.

    ``gpus``: fake GPUs to declare (0: no gres at all).  ``cred_expire`` (seconds, >= 5): the job
    credential lifetime, which is also how long a requeued job waits before it may run again.
    ``timeout``: how long to wait for the node to come up idle.
    """
    if cred_expire < 5:
        raise ValueError("Slurm rejects cred_expire below 5 s")
    ensure_installed()
    workdir = Path(workdir).resolve()
    workdir.mkdir(parents=True, exist_ok=True)
    with contextlib.ExitStack() as stack:
        munge_socket, munged = (None, None) if _munge_works(None) else _start_munged(workdir, stack)
        node = _short_hostname()
        conf = _write_conf(workdir, node, free_port(""), free_port(""), munge_socket, gpus, cred_expire)
        env = {**os.environ, "SLURM_CONF": str(conf)}
        cluster = SlurmCluster(workdir=workdir, conf=conf, env=env, node=node, gpus=gpus)
        if munged is not None:
            cluster.procs["munged"] = munged
        # teardown, in this order (ExitStack is LIFO): scancel everything, stop slurmd, stop
        # slurmctld, kill what outlived them, stop our munged (registered first, so last)
        stack.callback(_kill_leftovers, conf)
        for name in ("slurmctld", "slurmd"):
            out = open(workdir / "log" / f"{name}.out", "w")
            stack.callback(out.close)
            proc = subprocess.Popen([_exe(name), "-D"], env=env, stdout=out, stderr=subprocess.STDOUT,
                                    cwd=workdir, start_new_session=True, preexec_fn=_die_with_parent)  # fmt: skip
            cluster.procs[name] = proc
            stack.callback(_stop, proc)
        stack.callback(_cancel_quietly, cluster)
        cluster.wait_idle(timeout)
        yield cluster


def _cancel_quietly(cluster: SlurmCluster) -> None:
    if all(p.poll() is None for p in cluster.procs.values()):
        with contextlib.suppress(Exception):
            cluster.cancel_all()


def _kill_leftovers(conf: Path) -> None:
    for pid in _leftovers(conf):
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.kill(pid, signal.SIGKILL)
