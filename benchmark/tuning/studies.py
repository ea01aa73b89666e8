"""Storage and studies: a journal file or a database, a study created or joined (and refused where its command
differs), the heartbeat and the retry of a dead worker's trial, and a study left without its configuration.

Two custom pieces, on top of Optuna's: the retry rule (Optuna's RetryFailedTrialCallback retries every failure
alike; here a deliberate stop, Ctrl-C or SIGTERM, uses up no retry, while a death does) and the journal's pid
reaper (Optuna's heartbeat needs a database; on one machine a dead worker's pid is as good a sign)."""

import datetime
import inspect
import json
import os
import socket
import time
import warnings
from dataclasses import asdict

from .common import ROOT, SECRETS, fail, optuna, say
from .objective import CHECKPOINTS, Setup, random_return
from .process import alive, process_start

MAX_RERUNS = 3  # deliberate stops a trial may have before a stop uses up its retry
CONFIG_WAIT_S = 30  # how long a joining worker waits for the creator to store the configuration


def worker_identity() -> dict:
    return {"host": socket.gethostname(), "pid": os.getpid(), "start": process_start(os.getpid())}


def storage_label(spec: str) -> str:
    """The storage as it may be shown: a database URL with its password masked."""
    if "://" not in spec:
        return os.path.relpath(spec, ROOT) if os.path.abspath(spec).startswith(ROOT) else spec
    from sqlalchemy.engine import make_url

    return make_url(spec).render_as_string(hide_password=True)


def outage(error: BaseException | None) -> bool:
    """Is this a lost connection to the database (server down or restarting, network cut), anywhere in the chain
    of causes? Optuna wraps SQLAlchemy's errors in StorageInternalError."""
    import sqlalchemy.exc

    while error is not None:
        if isinstance(error, (sqlalchemy.exc.OperationalError, sqlalchemy.exc.InterfaceError)):
            return True
        if getattr(error, "connection_invalidated", False):
            return True
        error = error.__cause__ or error.__context__
    return False


# %% Retry


def retry(study, trial, why: str = "", counts: bool = True) -> None:
    """Queue again a failed trial whose worker died (found by the journal's dead-pid check or the heartbeat) or
    stopped: once, as a trial that kills its worker must not kill every worker in turn. A deliberate stop (Ctrl-C,
    SIGTERM: `counts=False`) is not the trial's doing and uses up no retry: the rerun records `rerun_of`; after
    MAX_RERUNS of them (SIGTERM may also be a scheduler's eviction, again and again) a stop counts too."""
    worker, attrs = trial.user_attrs.get("worker", {}), trial.user_attrs
    why = why or f"its worker {worker.get('host', '?')}:{worker.get('pid', '?')} died"
    counts = counts or attrs.get("reruns", 0) >= MAX_RERUNS
    if counts and "retry_of" in attrs:
        say(f"trial {trial.number} (a retry of trial {attrs['retry_of']}): {why}; marked failed, not retried again")
        return
    kept = {k: attrs[k] for k in ("retry_of", "reruns") if k in attrs}  # a retry stays a retry
    more = {"retry_of": trial.number} if counts else {"rerun_of": trial.number, "reruns": attrs.get("reruns", 0) + 1}
    params = trial.params or trial.system_attrs.get("fixed_params", {})  # an enqueued trial left before its suggest
    study.enqueue_trial(params, user_attrs={**kept, **more})
    say(f"trial {trial.number}: {why}; marked failed and queued to run again")


def origin(attrs: dict) -> str:
    """Which trials a queued one runs again, for its start line and the report."""
    pairs = (("rerun_of", "rerun"), ("retry_of", "retry"))
    found = [f"{word} of trial {attrs[key]}" for key, word in pairs if key in attrs]
    return f" ({', '.join(found)})" if found else ""


def dropped(number: int) -> str:
    return (
        f"trial {number} was failed by another worker while this one's heartbeat had stopped (paused, stalled or "
        "cut off from the database); its result is dropped"
    )


def heartbeat_stopped(study, trial) -> None:
    """Optuna's callback for a trial whose heartbeat is older than the grace period: its worker may be dead, or
    only paused (it then drops the trial when it goes on)."""
    worker = trial.user_attrs.get("worker", {})
    who = f"{worker.get('host', '?')}:{worker.get('pid', '?')}"
    retry(study, trial, f"the heartbeat of its worker {who} stopped (dead, paused, or cut off from the database)")


def reap_dead_workers(study, storage, me: dict) -> None:
    """Journal storage: fail the running trials of this host whose worker process is gone, and queue them
    again. A database does this through Optuna's heartbeat instead (any host)."""
    if isinstance(storage, optuna.storages.RDBStorage):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # experimental
            optuna.storages.fail_stale_trials(study)  # calls retry() for each
        return
    now = datetime.datetime.now()
    for trial in study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.RUNNING,)):
        worker = trial.user_attrs.get("worker")
        if worker is None:  # between ask() and its first attribute: only a worker killed right there stays so
            dead = (now - trial.datetime_start).total_seconds() > 120
        elif worker["host"] != me["host"] or worker == me:  # another machine's, or this worker's own
            continue
        else:
            dead = not alive(worker["pid"], worker["start"])
        if not dead:
            continue
        try:  # two workers may find it at once: the journal lets only the first write of FAIL through
            if not storage.set_trial_state_values(trial._trial_id, optuna.trial.TrialState.FAIL):
                continue
        except optuna.exceptions.UpdateFinishedTrialError:
            continue
        retry(study, trial)


# %% Storage


def connect(spec: str, heartbeat: int, error=fail):
    """A command's storage: a database URL's password (from the URL or $PGPASSWORD) into SECRETS, so that no line
    shows it; Optuna's logging and warnings quiet; a storage that cannot be opened, one line through `error`."""
    if "://" in spec:
        from sqlalchemy.engine import make_url

        try:
            password = make_url(spec).password
        except Exception:
            error("--storage is neither a database URL (dialect+driver://user@host/database) nor a file path")
        SECRETS.update(p for p in (password, os.environ.get("PGPASSWORD")) if p)
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
    # Heartbeats are recorded by the workers themselves; Optuna warns about them outside Study.optimize.
    warnings.filterwarnings("ignore", message="Heartbeat of storage is supposed to be used with Study.optimize")
    try:
        return open_storage(spec, heartbeat)
    except Exception as e:
        text = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        error(f"cannot open storage {storage_label(spec)}: {text}")


def open_storage(spec: str, heartbeat: int):
    """A journal file (a path), or a database (a URL) whose heartbeat fails and retries a dead worker's trial."""
    if "://" not in spec:
        journal = optuna.storages.journal
        os.makedirs(os.path.dirname(os.path.abspath(spec)), exist_ok=True)
        # The open() lock works where symlinks do not (some network and container filesystems).
        return optuna.storages.JournalStorage(
            journal.JournalFileBackend(spec, lock_obj=journal.JournalFileOpenLock(spec))
        )
    import sqlalchemy.exc
    from sqlalchemy.engine import make_url

    connect = {"connect_timeout": 10} if make_url(spec).get_backend_name() == "postgresql" else {}
    callback = "heartbeat_stale_trial_callback"  # Optuna 4.9's name for failed_trial_callback; we take 4.2 on
    if callback not in inspect.signature(optuna.storages.RDBStorage).parameters:
        callback = "failed_trial_callback"
    engine = {"pool_pre_ping": True, "connect_args": connect}
    for attempt in range(5):
        try:
            return optuna.storages.RDBStorage(
                spec,
                engine_kwargs=engine,
                heartbeat_interval=heartbeat,
                grace_period=2 * heartbeat,
                **{callback: heartbeat_stopped},
            )
        except (sqlalchemy.exc.IntegrityError, sqlalchemy.exc.ProgrammingError):
            # Workers started together on an empty database race to create Optuna's tables; the loser retries.
            if attempt == 4:
                raise
            time.sleep(0.5 + attempt)


def make_sampler_and_pruner(setup: Setup, pruner: str):
    # constant_liar: running trials count as bad guesses for now, so parallel workers do not all sample one point.
    sampler = optuna.samplers.TPESampler(multivariate=True, constant_liar=True)
    warmup = setup.report_step(CHECKPOINTS) // 4  # 25% of the (mean) budget
    if pruner == "none":
        return sampler, optuna.pruners.NopPruner()
    if pruner == "median":
        return sampler, optuna.pruners.MedianPruner(n_startup_trials=5, n_warmup_steps=warmup)
    threshold = float(pruner.removeprefix("threshold:"))
    side = {"lower": threshold} if setup.direction == "maximize" else {"upper": threshold}
    return sampler, optuna.pruners.ThresholdPruner(**side, n_warmup_steps=warmup)


# %% Studies


def open_study(
    storage, name: str, setup: Setup, enqueue: list[dict], pruner: str, me: dict, remove: str, mix_defaults: bool
):
    """Create the study, or join it; a study made by another command (direction, script, envs, ...) is refused."""
    sampler, pruner_obj = make_sampler_and_pruner(setup, pruner)
    try:  # create_study(load_if_exists=True), but knowing whether this worker made it
        study = optuna.create_study(
            storage=storage, study_name=name, direction=setup.direction, sampler=sampler, pruner=pruner_obj
        )
    except optuna.exceptions.DuplicatedStudyError:
        study = optuna.load_study(study_name=name, storage=storage, sampler=sampler, pruner=pruner_obj)
        return study, join_study(study, setup, enqueue, remove, mix_defaults)
    study.set_user_attr("creator", me)  # so that a worker waiting for the configuration sees if this one died
    if setup.baselines is None and setup.references:
        setup.baselines = [random_return(env) for env in setup.envs]
    for params in enqueue:
        study.enqueue_trial(params)
    study.set_user_attr("config", asdict(setup))  # last: the other workers wait for it
    return study, setup


def join_study(study, setup: Setup, enqueue: list[dict], remove: str, mix_defaults: bool) -> Setup:
    """A study that exists: the same command made it, or this one is refused; its flag sets new to it enqueued."""
    name = study.study_name
    if study.direction.name.lower() != setup.direction:
        made = "with" if setup.direction == "maximize" else "without"
        fail(
            f"study {name!r} exists and {study.direction.name.lower()}s (it was made {made} --target); this "
            f"command {setup.direction}s: use another --study"
        )
    stored = stored_setup(study, remove, wait=True)
    mine, theirs = asdict(setup), asdict(stored)
    names = {"envs": "env", "targets": "target", "space": "space (or --grid/--compare)", "references": "reference"}
    for key, value in json.loads(json.dumps(mine)).items():  # lists and tuples alike
        if key not in ("baselines", "enqueue", "defaults") and value != theirs[key]:
            flag = names.get(key, key.replace("_", "-"))
            fail(
                f"study {name!r} exists with --{flag} {theirs[key]} (this command: {value}); use another --study "
                "or the same flags"
            )
    check_defaults(name, stored, setup, mix_defaults)
    # Resumed or joined: its flag sets were enqueued when it was made; one new to it is enqueued now, once.
    known = stored.enqueue or []
    given = zip(setup.enqueue, enqueue, strict=True) if setup.enqueue else []  # --grid, --compare: none
    added = [(flags, params) for flags, params in given if flags not in known]
    for flags, params in added:
        study.enqueue_trial(params, user_attrs={"enqueued": flags})
    if added:
        stored.enqueue = [*known, *(flags for flags, _ in added)]
        study.set_user_attr("config", asdict(stored))
        flag_sets = ", ".join(repr(flags) for flags, _ in added)
        say(f"--enqueue: {len(added)} flag set(s) new to this study, enqueued: {flag_sets}")
    return stored


def check_defaults(name: str, stored: Setup, setup: Setup, mix_defaults: bool) -> None:
    """A study's trials run on the script defaults it began with: a worker whose script has others says so in a
    line and stops, unless told to mix them (--mix-defaults). A study from before they were recorded: no check."""
    if stored.defaults is None or setup.defaults is None:
        return
    then, now = stored.defaults, json.loads(json.dumps(setup.defaults))  # tuples as the stored lists
    changed = [k for k in sorted(then.keys() | now.keys()) if k not in then or k not in now or then[k] != now[k]]
    if not changed:
        return
    text = ", ".join(f"--{k} {flag_value(then, k)} then, {flag_value(now, k)} now" for k in changed)
    if not mix_defaults:
        fail(
            f"study {name!r} began with other {setup.script} defaults ({text}): its trials would mix the two; "
            "give --mix-defaults to run on with today's, or start another --study"
        )
    say(f"study {name!r} began with other {setup.script} defaults ({text}); --mix-defaults: this worker runs today's")


def flag_value(defaults: dict, name: str) -> str:
    """A default as a flag's words: `64 64`, `on`/`off` for a boolean, `(no such flag)` where the script has none."""
    if name not in defaults:
        return "(no such flag)"
    value = defaults[name]
    if isinstance(value, bool):
        return "on" if value else "off"
    return " ".join(map(str, value)) if isinstance(value, list) else str(value)


def stored_setup(study, remove: str, wait: bool = False) -> Setup:
    """The study's configuration; with `wait`, for up to 30 s while its creator writes it. A study left without
    one (its creator died first, or another tool made it) is refused with the command that removes it."""
    deadline = time.time() + (CONFIG_WAIT_S if wait else 0)
    while "config" not in study.user_attrs:
        creator = study.user_attrs.get("creator")
        if creator and creator["host"] == socket.gethostname() and not alive(creator["pid"], creator["start"]):
            why = f"its creating worker {creator['host']}:{creator['pid']} died before storing it"
            break  # no point waiting
        if time.time() >= deadline:
            why = f"{'none after 30 s: ' if wait else ''}its creator died before storing it, or another tool made it"
            break
        time.sleep(0.5)
    else:
        return Setup(**study.user_attrs["config"])
    fail(
        f"study {study.study_name!r} has no tune.py configuration ({why}): remove it with `{remove}` and run this "
        "command again"
    )


def delete_study(storage, name: str, label: str) -> None:
    """--delete-study: remove a study left without its configuration (not one that has it, nor one being made)."""
    try:
        study = optuna.load_study(study_name=name, storage=storage)
    except KeyError:
        fail(f"no study {name!r} in {label}")
    attrs, trials = study.user_attrs, study.get_trials(deepcopy=False)
    if "config" in attrs:
        fail(
            f"study {name!r} has its configuration and {len(trials)} trials: --delete-study removes only a study "
            "left without one (optuna delete-study removes any)"
        )
    creator = attrs.get("creator")
    if creator and creator["host"] == socket.gethostname() and alive(creator["pid"], creator["start"]):
        fail(f"study {name!r} is being created by the worker with pid {creator['pid']}: it is not left over")
    optuna.delete_study(study_name=name, storage=storage)
    say(f"study {name!r} removed from {label} (it held {len(trials)} trials)")
