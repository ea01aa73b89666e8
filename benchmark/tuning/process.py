"""One training run as a process: started in its own process group and temporary directory, its episodes.csv
read as it grows, paused (SIGSTOP) and continued, killed with everything it started. And whether a pid is still
the process it was, for the runs and for the workers."""

import ctypes
import glob
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time

import numpy as np

from .common import ROOT, run_env
from .objective import CHECKPOINTS, TARGET_WINDOW

TMP_PREFIX = "ppo_tune_"  # run directories are <tmp>/ppo_tune_<worker pid>_*: a dead worker's can be found


def process_start(pid: int) -> str | None:
    """A process's start time (Linux /proc), so that a reused pid is not taken for a living worker; None if the
    process is gone, a zombie, or there is no /proc."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()  # the name in parentheses may hold spaces
    except OSError:
        return None
    return None if fields[0] == "Z" else fields[19]  # fields 3 (state) and 22 (starttime) of proc(5)


def alive(pid: int, start: str | None) -> bool:
    if os.path.isdir("/proc"):
        return process_start(pid) is not None and (start is None or process_start(pid) == start)
    try:
        os.kill(pid, 0)
        return True
    except ProcessLookupError:
        return False
    except PermissionError:
        return True


def die_with_parent(parent: int):
    """preexec_fn: on Linux the run gets SIGKILL when this worker dies, even by SIGKILL: a killed worker
    leaves no training behind."""

    # Looked up here, in the parent: a dlopen between fork and exec can deadlock in a process with threads.
    prctl = ctypes.CDLL(None).prctl if sys.platform.startswith("linux") else None

    def set_signal() -> None:
        if prctl is not None:
            prctl(1, signal.SIGKILL)  # 1: PR_SET_PDEATHSIG
            if os.getppid() != parent:  # the worker died before prctl
                os._exit(1)

    return set_signal


def remove_dead_run_dirs(prefix: str = TMP_PREFIX) -> None:
    """Temporary run directories left by workers of this machine that were killed (their runs died with them):
    `<tmp>/<prefix><the worker's pid>_*` (benchmark/run.py's workers have their own prefix)."""
    for path in glob.glob(os.path.join(tempfile.gettempdir(), f"{prefix}*_*")):
        pid = os.path.basename(path)[len(prefix) :].split("_")[0]
        if pid.isdigit() and not alive(int(pid), None):
            shutil.rmtree(path, ignore_errors=True)


class Run:
    """One training run in its own process group and temporary directory; episodes.csv is read as it grows."""

    def __init__(self, command: list[str], label: str, budget: int, target: float | None, limit_s: float):
        self.command, self.label, self.budget, self.target, self.limit_s = command, label, budget, target, limit_s
        self.log_dir = tempfile.mkdtemp(prefix=f"{TMP_PREFIX}{os.getpid()}_")
        self.output = None
        try:
            self.output = open(os.path.join(self.log_dir, "output.txt"), "w")
            self.proc = self.start()
        except BaseException:  # no process (too many open files, a missing interpreter): no directory either
            if self.output is not None:
                self.output.close()
            shutil.rmtree(self.log_dir, ignore_errors=True)
            raise
        self.steps: list[int] = []  # global step at the end of each episode
        self.returns: list[float] = []
        self.solved_at: int | None = None  # first step at which the last TARGET_WINDOW returns reach the target
        self.returncode: int | None = None
        self.killed = False
        self.paused = False  # stopped (SIGSTOP) at a checkpoint, waiting for its trial's other runs
        # Time spent running, pauses left out; monotonic: a suspended machine's sleep does not count either.
        self._ran_s, self._since = 0.0, time.monotonic()
        self._csv, self._offset, self._partial = None, 0, ""
        self._tail: str | None = None  # the end of the run's output, kept when its directory is removed

    def start(self) -> subprocess.Popen:
        """The script in a session of its own (a Ctrl-C reaches only the worker), without the database's secrets."""
        argv = [sys.executable, os.path.join(ROOT, self.command[1]), *self.command[2:], "--log-dir", self.log_dir]
        return subprocess.Popen(
            argv,
            cwd=ROOT,
            stdout=self.output,
            stderr=subprocess.STDOUT,
            env=run_env(),
            start_new_session=True,
            preexec_fn=die_with_parent(os.getpid()),
        )

    def checkpoint_step(self, checkpoint: int) -> int:
        """The env step of checkpoint 1..9 in this run: that fraction of its own budget."""
        return self.budget * checkpoint // CHECKPOINTS

    def running_s(self) -> float:
        return self._ran_s + (0.0 if self.paused else time.monotonic() - self._since)

    def hung(self) -> bool:
        return self.returncode is None and self.running_s() > self.limit_s

    def poll(self) -> None:
        """Read the rows written since the last poll, then whether the process has ended (then all its rows)."""
        returncode = self.proc.poll()
        if self._csv is None:
            found = glob.glob(os.path.join(self.log_dir, "*", "episodes.csv"))
            self._csv = found[0] if found else None
        if self._csv is not None:
            with open(self._csv) as f:
                f.seek(self._offset)
                text = self._partial + f.read()
                self._offset = f.tell()
            *lines, self._partial = text.split("\n")  # a row being written stays for the next poll
            for line in lines:
                self.add_row(line.split(","))
        self.returncode = returncode

    def add_row(self, cols: list[str]) -> None:
        if len(cols) != 6 or cols[0] == "global_step":
            return
        self.steps.append(int(cols[0]))
        self.returns.append(float(cols[2]))
        window = self.returns[-TARGET_WINDOW:]
        # the scripts' own rule (np.mean of the window), so this is the step the run stopped at
        if self.target is not None and self.solved_at is None and len(window) == TARGET_WINDOW:
            if np.mean(window) >= self.target:
                self.solved_at = int(cols[0])

    def signal(self, sig: int) -> None:
        """To the run's whole process group: envs in subprocesses too."""
        try:
            os.killpg(self.proc.pid, sig)
        except ProcessLookupError:
            pass

    def pause(self) -> None:
        self.signal(signal.SIGSTOP)
        self._ran_s, self.paused = self.running_s(), True

    def resume(self) -> None:
        self.signal(signal.SIGCONT)
        self._since, self.paused = time.monotonic(), False

    def reached(self, step: int) -> bool:
        return self.returncode is not None or (bool(self.steps) and self.steps[-1] >= step)

    def episodes_until(self, step: int | None) -> tuple[list[float], list[int], int | None]:
        """Returns, steps and the solving step of the episodes that ended by `step` (None: all)."""
        if step is None:
            return self.returns, self.steps, self.solved_at
        n = next((i for i, s in enumerate(self.steps) if s > step), len(self.steps))
        solved = self.solved_at if self.solved_at is not None and self.solved_at <= step else None
        return self.returns[:n], self.steps[:n], solved

    def env_steps(self) -> int:
        """Env steps this run took: its summary line's, or (killed) the step of its last episode."""
        match = re.search(r"([\d,]+) steps, [\d.]+ s", self.last_output())
        return int(match.group(1).replace(",", "")) if match else (self.steps[-1] if self.steps else 0)

    def last_output(self, chars: int = 2000) -> str:
        if self._tail is not None:
            return self._tail[-chars:]
        self.output.flush()
        with open(self.output.name, errors="replace") as f:
            return f.read()[-chars:]

    def error(self) -> str | None:
        """None if the run ended well, or diverged (a non-finite loss stops a script with exit 1 and one
        `error:` line, and its episodes up to there are its result); else the last line it wrote."""
        lines = [line for line in self.last_output().replace("\r", "\n").splitlines() if line.strip()]
        if self.killed or self.returncode == 0 or (self.returncode == 1 and lines and ": error: " in lines[-1]):
            return None
        return f"exit {self.returncode}: {lines[-1] if lines else '(no output)'}"

    def close(self, kill: bool = False) -> None:
        """Stop the run if it is still going (SIGKILL, which a paused process gets too), read its last rows, and
        remove its directory. Once: a trial dropped while it ends may close it again."""
        if self._tail is not None:
            return
        if kill and self.proc.poll() is None:
            self.killed = True
            self.signal(signal.SIGKILL)
        self.proc.wait()
        self.poll()
        self._tail = self.last_output()
        self.output.close()
        shutil.rmtree(self.log_dir, ignore_errors=True)
