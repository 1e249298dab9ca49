"""One variant's tuning: an Optuna study driven by ask/tell, its trials run as sweep tasks.

The parent process alone talks to the study (``study.ask`` / ``study.tell``); a
trial's runs are :class:`~ffotsmc_cli.sweep.runner.Task`\\ s executed in-process
(one worker), on the sweep's forked pool (``--jobs N``) or on a Dask cluster
(``--scheduler``), by the sweep's own executors. So a SQLite study needs no shared
file system, and the Dask workers need no access to the storage. Up to ``jobs``
trials are asked at once; TPE's ``constant_liar`` keeps them apart.

**Failed trials** (a run that diverged, crashed, stopped for safety, or scored a
non-finite MAE) are told ``TrialState.FAIL`` with the reason as a user attribute;
they count against the budget (a gain that diverges is an answer) but are never
scored. **Pruning** happens between the Monte-Carlo draws of a robust objective:
after each draw the running mean of the scores so far is reported
(``trial.report``) and Optuna's ``MedianPruner`` may stop the trial
(``TrialState.PRUNED``). A plain objective is one run, with nothing in between
to report: stopping inside a run would need the lock-step loop to call back into
the study from the worker (which, on Dask, has no storage to call), so it is not
done; a run that diverges already ends at the divergence.

**Resuming**: the study lives in the storage under its name; running the same
command again continues it until the budget (trials with an outcome) is reached.
The study keeps a fingerprint of what it optimises (base config, variant, space,
--set, objective, seed); a different one is refused. The parent beats Optuna's
heartbeat (``RDBStorage(heartbeat_interval=...)``) for the trials it has in
flight, so the trials of a killed tuning are failed by
``optuna.storages.fail_stale_trials`` once their grace period has passed, and are
not counted (they have no outcome).
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import math
import threading
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ffotsmc_cli.config.overrides import Override
from ffotsmc_cli.config.types import ConfigError
from ffotsmc_cli.run.setup import StopFlag
from ffotsmc_cli.sweep.runner import LocalPool, Task, batch_units, run_dask, run_unit
from ffotsmc_cli.tune.objective import Objective, quantities, rows_score
from ffotsmc_cli.tune.space import Param

#: Seconds between heartbeats of the trials in flight, and after which a silent trial is stale.
HEARTBEAT_S = 5
GRACE_S = 30
#: The study's user attribute holding the fingerprint of what it optimises.
FINGERPRINT = "ffotsmc:fingerprint"
#: Outcomes that count against the budget (an interrupted or stale trial does not:
#: a trial failed as stale is marked ``stale`` first, see _fail_stale).
COUNTED = ("completed", "failed", "pruned")


@dataclass
class TuneSpec:
    """What one study optimises."""

    base: Path
    variant: str
    params: list[Param]
    fixed: list[Override]
    objective: Objective
    trials: int
    seed: int
    study_name: str
    storage: str
    pruner: str = "median"

    def fingerprint(self) -> str:
        doc = {
            "base": self.base.read_text(encoding="utf-8"),
            "variant": self.variant,
            "space": [p.__dict__ for p in self.params],
            "fixed": [str(o) for o in self.fixed],
            "objective": [self.objective.row, self.objective.robust]
            + ([[list(w) for w in self.objective.weights]] if self.objective.row == "ratio" else []),
            "draws": [[str(o) for o in d] for d in self.objective.draws],
            "seed": self.seed,
            "pruner": self.pruner,
        }
        return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()


@dataclass
class TuneOutcome:
    study: Any
    already_done: int
    ran: int = 0
    counts: dict[str, int] = field(default_factory=dict)
    wall_s: float = 0.0
    stopped_by: int | None = None
    #: Why the Dask cluster was given up (the trials in flight are not counted), or None.
    lost: str | None = None


#: The state a trial must be in for its outcome to hold (a tuning killed between
#: recording the outcome and telling the state leaves a RUNNING trial, later failed
#: as stale: it has no result).
_STATE_OF = {"completed": "COMPLETE", "failed": "FAIL", "pruned": "PRUNED"}


def trial_outcome(trial: Any) -> str | None:
    """The trial's outcome if it counts against the budget (see COUNTED), else None."""
    o = trial.user_attrs.get("outcome")
    return o if o in COUNTED and trial.state.name == _STATE_OF[o] else None


def counted(study: Any) -> int:
    return sum(1 for t in study.get_trials(deepcopy=False) if trial_outcome(t) is not None)


def default_storage(log_dir: str, config_name: str) -> str:
    folder = Path(log_dir)
    folder.mkdir(parents=True, exist_ok=True)
    return f"sqlite:///{folder / f'tune-{config_name}.db'}"


def open_study(spec: TuneSpec) -> Any:
    """Create or load the study; refuse one that optimises something else."""
    import optuna
    from sqlalchemy.exc import SQLAlchemyError

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            storage = optuna.storages.RDBStorage(
                spec.storage, heartbeat_interval=HEARTBEAT_S, grace_period=GRACE_S
            )
    except (SQLAlchemyError, ValueError, ImportError, ModuleNotFoundError) as exc:
        raise ConfigError(f"--storage: cannot open {spec.storage}: {str(exc).splitlines()[0]}") from None
    sampler = optuna.samplers.TPESampler(
        seed=spec.seed, constant_liar=True, n_startup_trials=TPE_STARTUP_TRIALS
    )
    pruner: Any = (
        optuna.pruners.MedianPruner(n_startup_trials=5, n_warmup_steps=1)
        if spec.pruner == "median"
        else optuna.pruners.NopPruner()
    )
    study = optuna.create_study(
        storage=storage,
        sampler=sampler,
        pruner=pruner,
        study_name=spec.study_name,
        direction="minimize",
        load_if_exists=True,
    )
    fp = spec.fingerprint()
    have = study.user_attrs.get(FINGERPRINT)
    if have is None:
        study.set_user_attr(FINGERPRINT, fp)
        study.set_user_attr("variant", spec.variant)
        study.set_user_attr("base", str(spec.base))
        study.set_user_attr("objective", spec.objective.describe())
        study.set_user_attr("seed", spec.seed)
    elif have != fp:
        raise ConfigError(
            f"study {spec.study_name!r} in {spec.storage} tunes something else (base config, variant, "
            "space, --set, objective or seed differ); give another --study name"
        )
    _fail_stale(study)
    return study


def _fail_stale(study: Any) -> None:
    """Fail the trials of a killed tuning (their heartbeat is older than GRACE_S), marked
    ``stale`` first. A tuning killed between recording a trial's outcome and telling
    its state leaves a running trial that already says "failed"; failed as stale by
    Optuna alone it would then count as a failed trial of the budget (the study's
    last, pushing out the real last one), though it has no result."""
    import optuna

    storage = study._storage  # noqa: SLF001 - the storage the study uses
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        try:
            stale = storage._get_stale_trial_ids(study._study_id)  # noqa: SLF001
        except AttributeError:  # a storage without heartbeats: nothing is stale
            stale = []
        for trial_id in stale:
            with contextlib.suppress(optuna.exceptions.UpdateFinishedTrialError):
                storage.set_trial_user_attr(trial_id, "outcome", "stale")
        optuna.storages.fail_stale_trials(study)


def base_point(spec: TuneSpec) -> dict[str, float] | None:
    """The config's own gains as a point of the space (factor 1 for a scaled key), or
    None when one of them lies outside the space or is not one number."""
    from ffotsmc_cli.config.experiment import overridden, read_document

    data = overridden(read_document(spec.base)[0], spec.fixed, spec.base)
    point: dict[str, float] = {}
    for p in spec.params:
        if p.scale:
            value: Any = 1.0
        else:
            node: Any = data
            for part in p.key.split("[", 1)[0].split("."):
                node = node.get(part) if isinstance(node, dict) else None
            ov = p.override(0.0)
            if isinstance(node, list):
                node = (
                    node[ov.index]
                    if ov.index is not None and ov.index < len(node)
                    else (node[0] if ov.index is None and len(set(node)) == 1 else None)
                )
            value = node
        if not isinstance(value, (int, float)) or isinstance(value, bool) or not p.low <= value <= p.high:
            return None
        point[p.key] = float(value)
    return point


class _Heartbeat:
    """Beats Optuna's heartbeat for the trials in flight (see the module docstring)."""

    def __init__(self, storage: Any) -> None:
        self.storage = storage
        self.ids: set[int] = set()
        self._lock = threading.Lock()
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._run, name="ffotsmc-tune-heartbeat", daemon=True)

    def __enter__(self) -> _Heartbeat:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._done.set()
        self._thread.join(timeout=5)

    def add(self, trial_id: int) -> None:
        with self._lock:
            self.ids.add(trial_id)
        self.storage.record_heartbeat(trial_id)

    def discard(self, trial_id: int) -> None:
        with self._lock:
            self.ids.discard(trial_id)

    def _run(self) -> None:
        while not self._done.wait(HEARTBEAT_S / 2):
            with self._lock:
                ids = list(self.ids)
            for tid in ids:
                try:
                    self.storage.record_heartbeat(tid)
                except Exception:  # noqa: BLE001, S112 - a finished trial or a lost connection: next beat
                    continue


def _execute(
    tasks: Sequence[Task], pool: LocalPool | None, scheduler: str | None, stop: StopFlag, batch: int = 1
) -> tuple[list[dict[str, Any]], str | None]:
    """The rows of ``tasks``, and why a Dask cluster was given up (None if it was not).
    On a MuJoCo base config the tasks go in batches (``sweep.runner.batch_units``): one
    per local worker, or ``batch`` a Dask task; in this process, all in one."""
    rows: list[dict[str, Any]] = []
    if scheduler:
        return rows, run_dask(tasks, scheduler, rows.append, stop, batch)
    elif pool is None or len(tasks) == 1:
        for u in batch_units(tasks, None, 1):  # in this process: no fork per trial
            rows.extend(run_unit(u))
            if rows[-1]["status"] == "interrupted" or stop.requested:
                break
    else:
        pool.run(tasks, rows.append, stop, None)
    return rows, None


def _cluster_threads(scheduler: str) -> int:
    from distributed import Client

    from ffotsmc_cli.sweep.runner import probe_scheduler

    probe_scheduler(scheduler)  # a silent server: one line, not a wait without end
    try:
        with Client(scheduler, timeout="10s") as client:
            return max(1, sum(client.nthreads().values()))
    except (OSError, TimeoutError) as exc:
        raise ConfigError(f"--scheduler: cannot reach the Dask scheduler at {scheduler}: {exc}") from None


OnTrial = Callable[[Any, str], None]


#: Trials TPE draws at random before it models anything (Optuna's default): a
#: budget of at most this many is a random search.
TPE_STARTUP_TRIALS = 10


def run_study(
    spec: TuneSpec,
    *,
    jobs: int | None = 1,
    scheduler: str | None = None,
    on_trial: OnTrial | None = None,
    batch: int | None = None,
) -> TuneOutcome:
    """Run trials until ``spec.trials`` have an outcome (module docstring). ``jobs``:
    trials at once (on Dask, by default, one per worker thread of the cluster).
    ``batch``: on a MuJoCo base config, trials asked at once per worker, run as one
    batch (``run/batch.py``); None or 1: one per worker, so the sampler sees the trials
    in the order it does without batches (more at once change what it has seen when it
    asks)."""
    study = open_study(spec)
    if scheduler and jobs is None:
        jobs = _cluster_threads(scheduler)
    outcome = TuneOutcome(study, already_done=counted(study))
    if not study.trials:
        point = base_point(spec)
        if point is not None:  # trial 0: the config's own gains, scored like any other
            study.enqueue_trial(point, user_attrs={"origin": "config"})
    started = time.monotonic()
    try:
        jobs = max(1, jobs or 1)
        # One pool for the whole study (its workers forked once), as large as a batch can be.
        local = LocalPool(jobs, spec.trials) if jobs > 1 and not scheduler else None
        with StopFlag() as stop, _Heartbeat(study._storage) as beat, local or contextlib.nullcontext():  # noqa: SLF001
            if spec.objective.row == "ratio" and spec.objective.reference is None:
                spec.objective, outcome.lost = _with_reference(spec, local, scheduler, stop)
                if stop.requested or outcome.lost is not None:
                    outcome.stopped_by = stop.signum
                    return outcome
            per = max(1, batch or 1)
            tuner = _Tuner(spec, study, jobs, scheduler, stop, beat, outcome, on_trial, local, per)
            while counted(study) < spec.trials and not stop.requested and outcome.lost is None:
                tuner.run_batch(min(tuner.jobs * per, spec.trials - counted(study)))
            outcome.stopped_by = stop.signum
    finally:
        outcome.wall_s = time.monotonic() - started
    return outcome


def _with_reference(
    spec: TuneSpec, pool: LocalPool | None, scheduler: str | None, stop: StopFlag
) -> tuple[Objective, str | None]:
    """The ratio objective with its reference: the config's own gains on every draw
    (``tune/objective.py``), and why the cluster was lost (None); ConfigError when one
    of those runs does not complete."""
    obj = spec.objective
    tasks = [
        dataclasses.replace(t, point=d)
        for d, t in enumerate(
            obj.tasks(str(spec.base), spec.variant, spec.fixed, [], f"tune-{spec.study_name}-ref")
        )
    ]
    done, lost = _execute(tasks, pool, scheduler, stop)
    if stop.requested or lost is not None:  # no result: the study is left as it was
        return obj, lost
    got = {r["point"]: r for r in done}
    ref = []
    for d in range(len(tasks)):
        row = got.get(d)
        if row is None or row.get("status") != "completed" or not row.get("mae"):
            why = "not run" if row is None else f"{row.get('status')}: {row.get('reason', '')}"
            raise ConfigError(
                f"--objective ratio: {spec.variant} with the config's own gains did not complete "
                f"draw {d} ({why}); the ratio needs them, use --objective mean"
            )
        ref.append(quantities(row))
    return dataclasses.replace(obj, reference=tuple(ref)), None


@dataclass
class _Tuner:
    """One batch of trials at a time: ask, run each draw of every live trial, tell."""

    spec: TuneSpec
    study: Any
    jobs: int
    scheduler: str | None
    stop: StopFlag
    beat: _Heartbeat
    outcome: TuneOutcome
    on_trial: OnTrial | None
    pool: LocalPool | None = None
    #: Trials per worker in a round, run as one batch where the plant batches.
    per_worker: int = 1

    def run_batch(self, n: int) -> None:
        from optuna.trial import TrialState

        spec, objective = self.spec, self.spec.objective
        with warnings.catch_warnings():  # "heartbeat is meant for optimize": it is beaten here
            warnings.simplefilter("ignore", UserWarning)
            batch = [self.study.ask() for _ in range(n)]
        tasks: dict[int, list[Task]] = {}
        for t in batch:
            self.beat.add(t._trial_id)  # noqa: SLF001
            tuned = [p.override(t.suggest_float(p.key, p.low, p.high, log=p.log)) for p in spec.params]
            t.set_user_attr("overrides", [str(o) for o in tuned])
            tasks[t.number] = objective.tasks(
                str(spec.base), spec.variant, spec.fixed, tuned, f"tune-{spec.study_name}"
            )
        rows: dict[int, list[dict[str, Any]]] = {t.number: [] for t in batch}
        live = {t.number: t for t in batch}
        interrupted = False
        last = len(objective.draws) - 1
        for d in range(last + 1):
            # Task.point carries the trial number, so each row finds its trial.
            todo = [dataclasses.replace(tasks[num][d], point=num) for num in live]
            done, lost = _execute(todo, self.pool, self.scheduler, self.stop, self.per_worker)
            got = {r["point"]: r for r in done}
            if lost is not None:
                self.outcome.lost = lost
            for num, trial in list(live.items()):
                row = got.get(num)
                if row is None or row["status"] == "interrupted":
                    interrupted = True
                    continue
                rows[num].append(row)
                score, why = rows_score(rows[num], objective)
                if score is None:
                    self._close(trial, rows[num], TrialState.FAIL, "failed", why)
                    del live[num]
                elif d < last:
                    trial.report(score_mean(rows[num], objective), d)
                    if trial.should_prune():
                        self._close(trial, rows[num], TrialState.PRUNED, "pruned", f"after {d + 1} draws")
                        del live[num]
            if interrupted or self.stop.requested or self.outcome.lost:
                break
        for num, trial in live.items():
            if interrupted or self.stop.requested or self.outcome.lost:
                self.beat.discard(trial._trial_id)  # noqa: SLF001
                trial.set_user_attr("outcome", "interrupted")  # not counted: run again on resume
                self.study.tell(trial, state=TrialState.FAIL)
            else:
                score, _ = rows_score(rows[num], objective)
                self._close(trial, rows[num], TrialState.COMPLETE, "completed", "", score)
        if interrupted and not self.stop.requested and not self.outcome.lost:
            self.stop.requested = "SIGINT"  # a run in this process caught SIGINT itself

    def _close(
        self,
        trial: Any,
        rows: Sequence[dict[str, Any]],
        state: Any,
        outcome: str,
        reason: str,
        value: float | None = None,
    ) -> None:
        """Tell the trial's end, with its outcome, reason, MAE and wall time as user attributes."""
        objective = self.spec.objective
        trial.set_user_attr("outcome", outcome)
        if reason:
            trial.set_user_attr("reason", reason)
        if rows and rows[0].get("mae"):
            trial.set_user_attr("mae", rows[0]["mae"])  # draw 0 (the plain objective: the run)
        trial.set_user_attr("wall_s", sum(float(r.get("wall_s") or 0.0) for r in rows))
        if len(rows) > 1:
            scores = [objective.score_run(r, d) for d, r in enumerate(rows) if r.get("mae")]
            trial.set_user_attr("scores", scores)
        if value is not None and not math.isfinite(value):
            state, value = type(state).FAIL, None
        if value is None:
            self.study.tell(trial, state=state)
        else:
            self.study.tell(trial, value, state=state)
        self.beat.discard(trial._trial_id)  # noqa: SLF001
        self.outcome.ran += 1
        self.outcome.counts[outcome] = self.outcome.counts.get(outcome, 0) + 1
        if self.on_trial:
            self.on_trial(self.study.trials[trial.number], "")


def score_mean(rows: Sequence[dict[str, Any]], objective: Objective) -> float:
    """The running value the pruner sees: the mean of the draws' scores so far."""
    vals = [objective.score_run(r, d) for d, r in enumerate(rows)]
    return float(sum(vals) / len(vals))
