"""A suite of `run.py` spread over machines: with `--storage`, each run (experiment, seed) of the suite is a trial of
an Optuna study in the tuner's storage (a PostgreSQL URL, or a journal file), and any number of workers, started on
any machines at any time, each take the next run that no one has.

    python benchmark/run.py --suite defaults --storage postgresql+psycopg://user@dbhost/db --workers 2   # each machine
    python benchmark/run.py --suite defaults --storage postgresql+psycopg://user@dbhost/db --aggregate-only

A run's way through the storage (Optuna's, opened as the tuner opens it: tuning/studies.py):
- made:     the first worker creates the study (`--study`, by default `suite-<name>`), enqueues a trial per run
            (its parameter `run`: the run's name, `<experiment>__<seed>`), and stores the suite's configuration
            last: each run's command, a hash of each script, and --heartbeat. A worker whose configuration
            differs is refused in a line.
- taken:    `study.ask()` pops a waiting trial, atomically in the storage; while the run goes, its worker records
            the trial's heartbeat (a database), or its pid stands for it (a journal, one machine).
- finished: the run's record and its episodes.csv (zlib, base64, in pieces that any database's TEXT column holds)
            become the trial's user attributes, then it is told COMPLETE. No filesystem is shared: the worker's own
            copy in results/<suite>/episodes/ is the one a one-machine run makes.
- lost:     a killed worker's heartbeat stops, and any worker fails its trial and queues the run again, once
            (tuning.studies.retry). Ctrl-C or SIGTERM puts the run back at once, using up no retry (exit 130, 143).
- gathered: `--aggregate-only` writes each finished run's files from the storage, then the one-machine tables.
A run finished twice (its worker was cut off from the database past the grace period while another ran it again)
is counted once: the first trial to finish it.
"""

import base64
import datetime
import hashlib
import json
import os
import signal
import sys
import threading
import time
import zlib

from tuning import studies
from tuning.common import ROOT, TrialState, mask, optuna, say
from tuning.studies import CONFIG_WAIT_S, outage, reap_dead_workers, retry, worker_identity

PARAM = "run"  # the trial parameter that names its run
PIECE = 60_000  # characters per user attribute: MySQL's TEXT holds 65,535 bytes (PostgreSQL's, a gigabyte)
SCRIPTS = ("ppo_discrete.py", "ppo_continuous.py", "benchmark/sb3_zoo.py")  # what a suite's runs execute
OUTAGE_POLL_S = 1.0  # while the database is unreachable, a try every second
OUTAGE_LIMIT_S = 600.0  # ... and after 10 minutes the worker stops (its runs go to others, through the heartbeat)
IDLE_POLL_S = 2.0  # nothing waiting, runs going elsewhere: how often to look again (one of them may come back)
WAIT = "wait"  # what SuiteWorker.take returns while no run waits but some run elsewhere


def fail(message: str, code: int = 2):
    """Bad input, or a storage that refuses this worker: one line on stderr, before any run starts."""
    print(f"run.py: error: {mask(message)}", file=sys.stderr)
    sys.exit(code)


class Stopped(Exception):
    """Ctrl-C or SIGTERM: the run is killed and put back."""


class Dropped(Exception):
    """Another worker failed this run's trial while this one's heartbeat had stopped, and queued the run again."""


class DatabaseLost(Exception):
    """The database stayed unreachable for OUTAGE_LIMIT_S: the worker stops (exit 1)."""


# %% The storage and the study


def connect(spec: str, heartbeat: int):
    """The tuner's storage (tuning.studies.connect), its errors in run.py's words."""
    return studies.connect(spec, heartbeat, error=fail)


def configuration(suite_name: str, study: str, commands: dict[str, str], heartbeat: int) -> dict:
    """What every worker of a suite must agree on: its study, its runs' commands, the scripts they execute, and the
    heartbeat (a worker beating slower than another's grace period would see its runs taken from it)."""
    scripts = {}
    for path in SCRIPTS:
        with open(os.path.join(ROOT, path), "rb") as f:
            scripts[path] = hashlib.sha256(f.read()).hexdigest()
    return {"suite": suite_name, "study": study, "runs": commands, "scripts": scripts, "heartbeat": heartbeat}


def open_suite(storage, config: dict, label: str):
    """Create the suite's study with a trial per run, or join it; a study made with another configuration (other
    flags, another checkout's scripts) is refused."""
    name = config["study"]
    sampler = optuna.samplers.RandomSampler()  # never sampled from: every parameter is fixed by enqueue_trial
    try:
        study = optuna.create_study(storage=storage, study_name=name, direction="maximize", sampler=sampler)
    except optuna.exceptions.DuplicatedStudyError:
        study = optuna.load_study(study_name=name, storage=storage, sampler=sampler)
        check_configuration(study, config, label)
        return study
    for stem in config["runs"]:  # in run.py's order, seed by seed: ask() pops the oldest waiting trial first
        study.enqueue_trial({PARAM: stem})
    study.set_user_attr("config", config)  # last: the other workers wait for it
    return study


def check_configuration(study, config: dict, label: str) -> None:
    deadline = time.time() + CONFIG_WAIT_S
    while "config" not in study.user_attrs and time.time() < deadline:
        time.sleep(0.5)
    remove = f"optuna delete-study --study-name {study.study_name} --storage <the URL>"
    stored = study.user_attrs.get("config")
    if stored is None:
        fail(f"study {study.study_name!r} in {label} has no suite configuration (its creator died first): `{remove}`")
    why = difference(stored, config)
    if why:
        fail(
            f"study {config['study']!r} in {label} was started {why}: give the flags it was started with, from the "
            f"same checkout, or another --study (or remove it: `{remove}`)"
        )


def difference(theirs: dict, mine: dict) -> str | None:
    """How the stored configuration differs from this worker's, in a few words; None if it does not."""
    there, here = theirs["runs"], mine["runs"]
    if there != here:
        missing = sorted(there.keys() - here.keys())
        extra = sorted(here.keys() - there.keys())
        changed = sorted(k for k in there.keys() & here.keys() if there[k] != here[k])
        parts = [f"{len(missing)} that this command has not, such as {missing[0]}"] if missing else []
        parts += [f"none of {len(extra)} that this command has, such as {extra[0]}"] if extra else []
        parts += [f"another command for {len(changed)}, such as `{there[changed[0]]}`"] if changed else []
        return f"with other runs ({'; '.join(parts)})"
    if theirs.get("heartbeat") != mine["heartbeat"]:
        return f"with --heartbeat {theirs.get('heartbeat')} (this command: {mine['heartbeat']})"
    scripts = [p for p, digest in mine["scripts"].items() if theirs["scripts"].get(p) != digest]
    if scripts:
        return f"with other scripts ({', '.join(scripts)} differ from this checkout's)"
    return None


def pack(text: str) -> dict[str, str]:
    """episodes.csv as user attributes: zlib, base64, in pieces of PIECE characters."""
    packed = base64.b64encode(zlib.compress(text.encode(), 9)).decode()
    pieces = [packed[i : i + PIECE] for i in range(0, len(packed), PIECE)]  # never empty: zlib writes a header
    return {f"episodes.{i}": piece for i, piece in enumerate(pieces)} | {"episodes.pieces": len(pieces)}


def unpack(attrs: dict) -> str:
    packed = "".join(attrs[f"episodes.{i}"] for i in range(attrs["episodes.pieces"]))
    return zlib.decompress(base64.b64decode(packed)).decode()


def finished_runs(study) -> dict:
    """The first finished trial of each run, by trial number (a run finished twice counts once)."""
    first = {}
    for trial in study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,)):
        first.setdefault(trial.params[PARAM], trial)
    return first


def last_100_mean(csv_text: str) -> float:
    """The trial's value: the mean return of the run's last 100 episodes (column 3 of episodes.csv); 0 for a run
    without a finished episode, as Optuna fails a trial told NaN."""
    returns = [float(line.split(",")[2]) for line in csv_text.splitlines()[1:] if line]
    tail = returns[-100:]
    return sum(tail) / len(tail) if tail else 0.0


UNOWNED_S = 120  # a running trial without a worker's name this long was asked for by a worker that died at once


def reap_unowned(study, storage) -> None:
    """Fail and queue again the runs whose worker died between ask() and naming itself on the trial (within
    milliseconds, or cut off from the database there): neither the heartbeat nor the journal's pid check sees them."""
    now = datetime.datetime.now()
    for trial in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        if "worker" in trial.user_attrs or (now - trial.datetime_start).total_seconds() < UNOWNED_S:
            continue
        try:  # two workers may find it at once: only the first write of FAIL goes through
            if storage.set_trial_state_values(trial._trial_id, TrialState.FAIL) is False:
                continue
        except optuna.exceptions.UpdateFinishedTrialError:
            continue
        retry(study, storage.get_trial(trial._trial_id), "its worker died as it took it")


# %% The worker


class SuiteWorker:
    """`slots` threads, each taking the next waiting run of the study and running it through `run(stem, tick)`
    (run.py's run_one, which calls `tick` every second and returns the run's record and the path of its
    episodes.csv), until no run is waiting or running anywhere."""

    def __init__(self, study, storage, run, heartbeat: int):
        self.study, self.storage, self.run, self.heartbeat = study, storage, run, heartbeat
        self.database = isinstance(storage, optuna.storages.RDBStorage)
        self.me = worker_identity()
        self.choices = sorted(study.user_attrs["config"]["runs"])
        self.signal: int | None = None  # SIGINT or SIGTERM, once one came
        self.errors: list[BaseException] = []  # what ended a slot other than the suite's end or a signal
        self.lock = threading.Lock()
        self.outage_since: float | None = None

    def work(self, slots: int) -> int:
        """Run the slots; the exit code: 0, or 130 / 143 after a Ctrl-C / SIGTERM (the runs put back)."""
        previous = {sig: signal.signal(sig, self.stop_soon) for sig in (signal.SIGINT, signal.SIGTERM)}
        threads = [threading.Thread(target=self.slot, daemon=True) for _ in range(slots)]
        try:
            for thread in threads:
                thread.start()
            while any(t.is_alive() for t in threads):  # not join(): the signal handlers run in this thread
                time.sleep(0.2)
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
        if self.signal is not None:
            name = signal.Signals(self.signal).name
            if self.errors:  # the database was unreachable: the runs' trials are failed by the heartbeat instead
                say(f"stopped by {name}, the database unreachable; its runs go back once their heartbeat is old")
            else:
                say(f"stopped by {name}; its runs went back to the suite")
            return 128 + self.signal
        if self.errors:
            raise self.errors[0]
        return 0

    def stop_soon(self, signum, frame) -> None:
        """A second Ctrl-C or SIGTERM ends the worker at once (the heartbeat then gives its runs to others)."""
        if self.signal is not None:
            signal.signal(signum, signal.SIG_DFL)
            os.kill(os.getpid(), signum)
        self.signal = signum

    def slot(self) -> None:
        try:
            while self.signal is None and not self.errors:
                taken = self.take()
                if taken is None:
                    return
                if taken == WAIT:
                    time.sleep(IDLE_POLL_S)
                    continue
                self.execute(*taken)
        except BaseException as e:
            self.errors.append(e)

    def take(self):
        """The next waiting run as (trial, its run's name); WAIT while none waits but some run elsewhere (a dead
        worker's may come back); None once the suite has no run waiting or running. Each storage step is tried
        again through an outage; ask() once: asked again, it would leave the first trial running, unowned."""
        if not self.call(self.anything_waiting):
            return WAIT if self.call(self.anything_running) else None
        trial = self.call(self.study.ask)
        stem = self.call(lambda: self.own(trial))
        if stem is None:  # another worker took the last waiting run since the count: ask() made an empty trial
            self.call(lambda: self.drop_empty(trial))
            return WAIT
        if self.call(lambda: self.finished_before(trial, stem)):
            say(f"{stem} (trial {trial.number}): already finished by a worker the heartbeat had given up on; skipped")
            return WAIT
        return trial, stem

    def anything_waiting(self) -> bool:
        reap_dead_workers(self.study, self.storage, self.me)  # a dead worker's runs: failed and queued again
        reap_unowned(self.study, self.storage)
        return bool(self.study.get_trials(deepcopy=False, states=(TrialState.WAITING,)))

    def anything_running(self) -> bool:
        return bool(self.study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)))

    def own(self, trial) -> str | None:
        """The heartbeat at once (or a run whose worker dies now goes unseen), the run's parameter (so that
        tuning.studies.retry queues it again) and this worker's name on the trial; the run's name, if it has one."""
        if self.database:
            self.storage.record_heartbeat(trial._trial_id)
        stem = self.storage.get_trial(trial._trial_id).system_attrs.get("fixed_params", {}).get(PARAM)
        if stem is not None:
            trial.suggest_categorical(PARAM, self.choices)
            trial.set_user_attr("worker", self.me)
        return stem

    def drop_empty(self, trial) -> None:
        trial.set_user_attr("empty", True)
        self.study.tell(trial, state=TrialState.FAIL, skip_if_finished=True)

    def finished_before(self, trial, stem: str) -> bool:
        """A run queued again that a late worker stored after all (see store): its trial fails, unrun."""
        attrs = self.storage.get_trial(trial._trial_id).user_attrs
        if ("retry_of" not in attrs and "rerun_of" not in attrs) or stem not in finished_runs(self.study):
            return False
        trial.set_user_attr("finished_before", True)
        self.study.tell(trial, state=TrialState.FAIL, skip_if_finished=True)
        return True

    def execute(self, trial, stem: str) -> None:
        """Run it, then store it; a signal puts it back, a failed script fails its trial (no retry: it would fail
        again), a drop leaves it to the worker that took it over."""
        say(f"{stem} (trial {trial.number}) started")
        beat = {"at": time.time()}
        try:
            record, csv_path = self.run(stem, lambda: self.tick(trial, beat))
        except Stopped:
            self.call(lambda: self.put_back(trial, "its worker was stopped", counts=False))
            return
        except Dropped:
            say(f"{stem} (trial {trial.number}) was failed by another worker while this one's heartbeat had stopped")
            return
        except RuntimeError as e:  # run_one: the script failed, or printed no evaluation
            error = str(e)
            if self.signal is not None:  # a Ctrl-C from the terminal can reach the run first
                self.call(lambda: self.put_back(trial, "its worker was stopped", counts=False))
            else:
                self.call(lambda: self.fail_run(trial, stem, error))
            return
        with open(csv_path, newline="") as f:  # as written: the csv module ends its rows with \r\n
            text = f.read()
        with self.lock:  # a database lost during the run: storing it gets the whole of OUTAGE_LIMIT_S
            if self.outage_since is not None:
                self.outage_since = time.monotonic()
        self.call(lambda: self.store(trial, stem, record, text))
        head = record["summary"].splitlines()[0].split(";")[0] if record["summary"] else ""
        say(f"{stem} (trial {trial.number}) finished: {head}, eval {record['eval']['mean']:.2f}")

    def tick(self, trial, beat: dict) -> None:
        """Every second of a run: a signal stops it; with a database, the heartbeat every --heartbeat seconds. The
        database lost, the run goes on; back, a trial no longer running was given up on: the run is dropped."""
        if self.signal is not None:
            raise Stopped
        if not self.database or time.time() - beat["at"] < self.heartbeat:
            return
        try:
            if self.storage.get_trial(trial._trial_id).state != TrialState.RUNNING:
                raise Dropped
            self.storage.record_heartbeat(trial._trial_id)
            beat["at"] = time.time()
            self.reachable()
        except Dropped:
            raise
        except Exception as e:
            if not outage(e):
                raise
            self.unreachable(e, during_run=True)

    def store(self, trial, stem: str, record: dict, text: str) -> None:
        """The record and the episodes, then COMPLETE. A trial another worker failed meanwhile (this one was cut off
        past the grace period) is stored as a new finished trial all the same: no finished run is lost."""
        attrs = {"record": record, **pack(text)}
        value = last_100_mean(text)
        try:
            for key, item in attrs.items():
                trial.set_user_attr(key, item)
            told = self.study.tell(trial, value, skip_if_finished=True)
            if told.state != TrialState.COMPLETE:
                raise optuna.exceptions.UpdateFinishedTrialError(f"trial {trial.number} is {told.state.name}")
        except optuna.exceptions.UpdateFinishedTrialError:
            distributions = {PARAM: optuna.distributions.CategoricalDistribution(self.choices)}
            late = {**attrs, "worker": self.me, "late_for": trial.number}
            finished = optuna.trial.create_trial(
                value=value, params={PARAM: stem}, distributions=distributions, user_attrs=late
            )
            self.study.add_trial(finished)
            say(f"{stem} (trial {trial.number}): given up on while this worker was cut off; stored all the same")

    def put_back(self, trial, why: str, counts: bool) -> None:
        """Fail the run's trial and queue the run again; one another worker failed already, it queued again."""
        if self.storage.get_trial(trial._trial_id).state != TrialState.RUNNING:
            return
        frozen = self.study.tell(trial, state=TrialState.FAIL, skip_if_finished=True)
        retry(self.study, frozen, why, counts=counts)

    def fail_run(self, trial, stem: str, error: str) -> None:
        trial.set_user_attr("error", error[-4000:])
        self.study.tell(trial, state=TrialState.FAIL, skip_if_finished=True)
        lines = [line.strip(" │╭╮╰╯─") for line in error.splitlines()]  # tyro draws a box around its errors
        lines = [line for line in lines if line]
        said = [line for line in lines if "error" in line.lower() or "unrecognized" in line.lower()] or lines or [""]
        say(f"{stem} (trial {trial.number}) failed: {said[-1]}; its trial keeps the output")

    def call(self, step):
        """A storage step, tried again every OUTAGE_POLL_S while the database is unreachable."""
        while True:
            try:
                result = step()
            except Exception as e:
                if not (self.database and outage(e)):
                    raise
                self.unreachable(e)
                if self.signal is not None:  # stopped meanwhile: the heartbeat will give the runs back
                    raise Stopped from e
                time.sleep(OUTAGE_POLL_S)
                continue
            self.reachable()
            return result

    def unreachable(self, error: BaseException, during_run: bool = False) -> None:
        """Said once per outage; past OUTAGE_LIMIT_S the worker stops, but not in the middle of a run."""
        cause = error
        while cause.__cause__ is not None:
            cause = cause.__cause__
        text = str(cause).strip().splitlines()[0] if str(cause).strip() else type(cause).__name__
        with self.lock:
            if self.outage_since is None:
                self.outage_since = time.monotonic()
                say(f"database unreachable ({text}); the runs go on, trying again every {OUTAGE_POLL_S:g} s")
            elif not during_run and time.monotonic() - self.outage_since > OUTAGE_LIMIT_S:
                raise DatabaseLost(f"the database was unreachable for {OUTAGE_LIMIT_S:g} s, the last error: {text}")

    def reachable(self) -> None:
        with self.lock:
            if self.outage_since is not None:
                say(f"database reachable again after {time.monotonic() - self.outage_since:.0f} s")
                self.outage_since = None


# %% What run.py calls


def share(storage, label: str, config: dict, run, slots: int, heartbeat: int) -> None:
    """Create or join the suite's study and run this machine's share of it, `slots` runs at a time. A Ctrl-C or
    SIGTERM exits 130 or 143 once the runs went back; a database lost for good, 1."""
    study = open_suite(storage, config, label)
    worker = SuiteWorker(study, storage, run, heartbeat)
    say(f"suite {config['suite']!r} in {label}: {len(config['runs'])} runs; this worker takes {slots} at a time")
    try:
        code = worker.work(slots)
    except DatabaseLost as e:
        fail(f"{e}; this worker stopped (the runs it finished are in the storage, or in its own results)", code=1)
    if code:
        sys.exit(code)


def gather(storage, label: str, config: dict, out_dir: str) -> list[str]:
    """Each finished run's episodes.csv and record, from the storage into `out_dir/episodes/` as run_one writes
    them; returns the suite's runs that have none."""
    try:
        study = optuna.load_study(study_name=config["study"], storage=storage)
    except KeyError:
        fail(f"no study {config['study']!r} in {label}: start the suite's workers with this --storage first")
    finished = finished_runs(study)
    os.makedirs(os.path.join(out_dir, "episodes"), exist_ok=True)
    for stem, trial in finished.items():
        if stem not in config["runs"]:
            continue
        path = os.path.join(out_dir, "episodes", stem)
        with open(path + ".csv.tmp", "w", newline="") as f:
            f.write(unpack(trial.user_attrs))
        os.replace(path + ".csv.tmp", path + ".csv")
        with open(path + ".json.tmp", "w") as f:
            json.dump(trial.user_attrs["record"], f, indent=1)
        os.replace(path + ".json.tmp", path + ".json")  # last, as run_one writes it
    missing = [stem for stem in config["runs"] if stem not in finished]
    say(f"{len(config['runs']) - len(missing)} of {len(config['runs'])} runs of the suite finished in {label}")
    return missing
