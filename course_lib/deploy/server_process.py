"""The policy server as a child process: started, waited for, stopped, killed, started again.

Why a module of its own: a notebook or a script that deploys a policy runs ``python -m
course_lib.deploy.server`` beside itself and must know when it is ready, why it died and how to end it
cleanly; that process management is the same whatever is served, and needs none of the server's code (it
starts the server by its module name).

* :func:`start_server_process` runs the server as a child process, waits until it answers ``health`` and
  hands back a :class:`ServerProcess` (``stop()``, ``kill()``, ``respawn()``, a ``with`` block, its output
  in a log file of the workspace). A server that dies on start-up raises :class:`ServerFailed` with the last
  lines of that log, which say why.
* :func:`default_socket_path`: a socket in a new folder only you can enter, removed with the server.

Asked for a slower model or injected faults (:mod:`course_lib.deploy.fakes`), it runs ``python -m
course_lib.deploy.session`` instead, the server's command line plus those options. Servers still running
when this process exits are killed.
"""

from __future__ import annotations

import atexit
import os
import shlex
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

from course_lib.config import load_config
from course_lib.deploy.client import PolicyClient, ServerUnavailable
from course_lib.deploy.fakes import FAULTS
from course_lib.deploy.listening import TOKEN_ENVIRONMENT
from course_lib.scheduling import normal_priority

SERVER_MODULE = "course_lib.deploy.server"
SESSION_MODULE = "course_lib.deploy.session"
START_TIMEOUT_S = 120.0
"""How long a server may take to answer its first ``health``: loading LeRobot and a checkpoint takes
about 8 s on a 2-core machine, a VLA longer; a minute or two leaves room for a busy machine."""
STOP_TIMEOUT_S = 20.0
"""After Ctrl-C (SIGINT), how long the server may take to hang up and remove its socket before it is killed."""
POLL_S = 0.1
LOG_TAIL_LINES = 20
_STARTED: list[ServerProcess] = []  # every server this process started, stopped at exit if still running


class ServerFailed(RuntimeError):
    """The server process exited, or never answered, before it was ready; the message holds its log's tail."""


@dataclass
class ServerProcess:
    """A policy server running as a child process (see :func:`start_server_process`)."""

    kind: str
    command: list[str]
    process: subprocess.Popen
    log_path: Path
    socket_path: Path | None = None
    tcp: str | None = None
    token: str | None = field(default=None, repr=False)
    started_at: float = field(default_factory=time.monotonic)
    """``time.monotonic()`` when the process was started."""

    @property
    def pid(self) -> int:
        return self.process.pid

    @property
    def alive(self) -> bool:
        return self.process.poll() is None

    @property
    def command_line(self) -> str:
        """The command as you would type it in a terminal (the token stays in the environment)."""
        return shlex.join(self.command)

    def client(self, timeout_s: float = 1.0) -> PolicyClient:
        """A new client for this server (close it, or use it in a ``with`` block)."""
        return PolicyClient(socket_path=self.socket_path, tcp=self.tcp, token=self.token, timeout_s=timeout_s)

    def health(self) -> dict[str, Any]:
        with self.client(timeout_s=5.0) as client:
            return client.health()

    def wait_ready(self, timeout_s: float = START_TIMEOUT_S) -> dict[str, Any]:
        """Block until the server answers ``health`` (its answer), or raise :class:`ServerFailed`."""
        deadline = time.monotonic() + timeout_s
        with self.client(timeout_s=2.0) as client:
            while True:
                if not self.alive:
                    raise ServerFailed(self._failure(f"exited with status {self.process.returncode} before it "
                                                     "answered"))
                try:
                    return self._own(client.health())
                except ServerUnavailable:
                    pass
                if time.monotonic() > deadline:
                    self.kill()
                    raise ServerFailed(self._failure(f"did not answer within {timeout_s:g} s, so it was killed"))
                time.sleep(POLL_S)

    def stop(self, timeout_s: float = STOP_TIMEOUT_S) -> int:
        """Ask it to stop as Ctrl-C does (it hangs up on clients and removes its socket); kill it if it does not."""
        if self.alive:
            self.process.send_signal(signal.SIGINT)
            try:
                self.process.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.kill()
        status = self.process.wait()
        remove_private_folder(self.socket_path)
        return status

    def kill(self) -> int:
        """End it at once, as a crash would (SIGKILL): no clean-up, a stale socket file stays behind."""
        if self.alive:
            self.process.kill()
        return self.process.wait()

    def respawn(self, wait: bool = True, timeout_s: float = START_TIMEOUT_S) -> ServerProcess:
        """Start the same server again (same command, same socket, a new log): after a crash, or to restart it."""
        return _launch(self.kind, self.command, self.log_path.parent, self.socket_path, self.tcp, self.token,
                       wait, timeout_s)

    def log_tail(self, lines: int = LOG_TAIL_LINES) -> str:
        """The last ``lines`` lines the server printed (stdout and stderr)."""
        try:
            text = self.log_path.read_text(errors="replace")
        except FileNotFoundError:
            return ""
        return "\n".join(text.splitlines()[-lines:])

    def __enter__(self) -> ServerProcess:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.stop()

    def _own(self, health: dict[str, Any]) -> dict[str, Any]:
        """``health``, if it came from this process: an older server at the same address has been up longer."""
        if health.get("uptime_s", 0.0) > time.monotonic() - self.started_at + 1.0:
            self.kill()
            raise ServerFailed(f"another policy server already answers at {self.client().where} (up for "
                               f"{health['uptime_s']:.0f} s): stop it, or choose another socket path or port")
        return health

    def _failure(self, what: str) -> str:
        tail = self.log_tail() or "(it printed nothing)"
        return (f"the policy server ({self.command_line}) {what}. The last lines of its log "
                f"{self.log_path}:\n{tail}")


def start_server_process(kind: str, policy_path: str | Path | None = None, socket_path: str | Path | None = None,
                         tcp: str | None = None, token: str | None = None, min_compute_s: float = 0.0,
                         fault: str | None = None, fault_every: int = 3, log_dir: str | Path | None = None,
                         wait: bool = True, timeout_s: float = START_TIMEOUT_S) -> ServerProcess:
    """Start ``python -m course_lib.deploy.server --kind KIND --policy PATH --socket PATH`` (or ``--tcp``).

    With ``wait`` (the default) it returns once the server answers ``health``; a server that dies first
    raises :class:`ServerFailed` with the tail of its log. ``wait=False`` returns at once: call
    :meth:`ServerProcess.wait_ready` later. The log goes to ``log_dir`` (default: the workspace's
    ``logs`` folder). The token travels in the environment (``$POLICY_SERVER_TOKEN``), not in the
    command line, where any user of the machine could read it. ``min_compute_s`` and ``fault`` (see
    :class:`~course_lib.deploy.fakes.SlowPolicy`, :class:`~course_lib.deploy.fakes.FaultyPolicy`) run
    ``python -m course_lib.deploy.session`` instead, which serves the same policy through the wrapper.
    """
    if (socket_path is None) == (tcp is None):
        raise ValueError("give the server exactly one place to listen: socket_path=PATH or tcp='HOST:PORT'")
    if policy_path is not None and not Path(policy_path).exists():
        raise FileNotFoundError(f"no policy at {policy_path}: pass a checkpoint folder (ensure_policy() returns "
                                "the course's) or a training run's folder")
    if fault is not None and fault not in FAULTS:
        raise ValueError(f"unknown fault {fault!r}; faults: {', '.join(FAULTS)}")
    # The dummy has a delay of its own; anything else slowed or faulty needs the session's wrappers.
    module = SESSION_MODULE if fault is not None or (min_compute_s > 0 and kind != "dummy") else SERVER_MODULE
    command = [sys.executable, "-m", module, "--kind", kind]
    if policy_path is not None:
        command += ["--policy", str(policy_path)]
    command += ["--socket", str(socket_path)] if socket_path is not None else ["--tcp", tcp]
    if module == SESSION_MODULE:
        command += ["--min-compute-s", f"{min_compute_s:g}"]
        if fault is not None:
            command += ["--fault", fault, "--fault-every", str(fault_every)]
    elif min_compute_s > 0:  # the dummy's own delay does the same
        command += ["--delay-s", f"{min_compute_s:g}"]
    log_dir = Path(log_dir) if log_dir is not None else load_config().logs_dir
    return _launch(kind, command, log_dir, Path(socket_path) if socket_path is not None else None, tcp, token,
                   wait, timeout_s)


def _launch(kind: str, command: list[str], log_dir: Path, socket_path: Path | None, tcp: str | None,
            token: str | None, wait: bool, timeout_s: float) -> ServerProcess:
    log_path = _new_log_path(log_dir, kind)
    environment = {**os.environ, "PYTHONUNBUFFERED": "1"}
    if token:
        environment[TOKEN_ENVIRONMENT] = token
    normal_priority()  # a child of a thread a video encoder raised would inherit its real-time priority
    with open(log_path, "w") as log:
        log.write(f"# {datetime.now().isoformat(timespec='seconds')}: {' '.join(command)}\n")
        log.flush()
        process = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                   env=environment)
    server = ServerProcess(kind, command, process, log_path, socket_path, tcp, token)
    _STARTED.append(server)
    if wait:
        server.wait_ready(timeout_s)
    return server


@atexit.register
def _stop_leftover_servers() -> None:
    """A notebook that failed before its ``stop()`` must not leave servers running after its kernel exits."""
    for server in _STARTED:
        if server.alive:
            server.kill()


SOCKET_FOLDER_PREFIX = "so100-policy-"


def default_socket_path() -> Path:
    """``policy.sock`` in a new folder only you can enter, short enough for a socket (107 bytes).

    The folder goes when the server that listened there is stopped (:meth:`ServerProcess.stop`).
    """
    return Path(tempfile.mkdtemp(prefix=SOCKET_FOLDER_PREFIX)) / "policy.sock"


def remove_private_folder(socket_path: Path | None) -> None:
    """Remove the folder :func:`default_socket_path` made, once it is empty (a stale socket keeps it)."""
    if socket_path is None:
        return
    folder = socket_path.parent
    if folder.name.startswith(SOCKET_FOLDER_PREFIX) and folder.parent == Path(tempfile.gettempdir()):
        try:
            folder.rmdir()
        except OSError:  # not empty (a killed server's socket file), or already gone
            pass


def _new_log_path(folder: Path, kind: str) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    for attempt in range(1000):
        path = folder / f"policy_server_{kind}_{stamp}{f'_{attempt}' if attempt else ''}.log"
        if not path.exists():
            return path
    raise FileExistsError(f"too many server logs started in the same second in {folder}")
