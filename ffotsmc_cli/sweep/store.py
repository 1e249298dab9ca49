"""The results of a sweep in one SQLite file (the standard library's ``sqlite3``).

Tables:

* ``sweep`` (key, value): the sweep file's text and fingerprint, the base config's
  path and text, the variants, the version and start time;
* ``points`` (point, grid, draw, seed, params): every point, with its axis values
  as JSON, written before the first run;
* ``runs``: one row per (point, variant), the primary key, so a resumed sweep can
  neither lose nor duplicate a run: ``status``, ``reason``, ``samples``,
  ``planned``, ``wall_s``, ``log_path`` (when kept), ``attempts``, ``worker``,
  ``finished_utc``, the MAE and peak error per row as JSON (``mae``,
  ``max_error``) and as columns (``mae_joint1`` ... ``mae_z``, ``max_joint1`` ...),
  in degrees or mm like the paper's tables.

Only the parent process writes, one committed transaction per finished run, in
WAL mode: a sweep killed at any moment keeps every row it reported. A run that
was interrupted (Ctrl-C) is not written, so ``--resume`` runs it again.
"""

from __future__ import annotations

import fcntl
import json
import math
import re
import sqlite3
from collections.abc import Iterable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from ffotsmc_cli.config.types import ConfigError

_SCHEMA = """
CREATE TABLE IF NOT EXISTS sweep (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS points (
    point INTEGER PRIMARY KEY, grid INTEGER NOT NULL, draw INTEGER NOT NULL,
    seed INTEGER NOT NULL, params TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS runs (
    point INTEGER NOT NULL REFERENCES points(point),
    variant TEXT NOT NULL,
    seed INTEGER NOT NULL,
    status TEXT NOT NULL,
    reason TEXT NOT NULL DEFAULT '',
    samples INTEGER,
    planned INTEGER,
    wall_s REAL,
    log_path TEXT,
    attempts INTEGER NOT NULL DEFAULT 1,
    worker TEXT,
    finished_utc TEXT NOT NULL,
    mae TEXT NOT NULL DEFAULT '{}',
    max_error TEXT NOT NULL DEFAULT '{}',
    metrics TEXT NOT NULL DEFAULT '{}',
    PRIMARY KEY (point, variant)
);
"""

_ROW = re.compile(r"^(joint\d+|x|y|z)$")


class ResultStore:
    """A sweep's SQLite file (module docstring)."""

    def __init__(self, path: str | Path, lock: bool = False) -> None:
        self.path = Path(path)
        self._lock: Any = None
        if lock:
            self._take_lock()
        try:
            self.db = sqlite3.connect(self.path, timeout=30)
            self.db.execute("PRAGMA journal_mode=WAL")
            self.db.execute("PRAGMA synchronous=NORMAL")
            self.db.executescript(_SCHEMA)
        except sqlite3.OperationalError as exc:  # unwritable, locked, read-only file system
            if self._lock is not None:
                self._lock.close()
            raise ConfigError(f"{self.path}: cannot write the results file: {exc}") from None
        self._columns = {r[1] for r in self.db.execute("PRAGMA table_info(runs)")}
        if "metrics" not in self._columns:  # a results file from before the other metrics
            with self.db:
                self.db.execute("ALTER TABLE runs ADD COLUMN metrics TEXT NOT NULL DEFAULT '{}'")
            self._columns.add("metrics")

    def _take_lock(self) -> None:
        """Hold an exclusive ``flock`` on the file while this process writes rows to it:
        two sweeps writing one file (two --resume at once) would each run every run
        still missing. (SQLite's own locks are POSIX record locks, which are
        independent of ``flock`` on Linux, so the two do not interfere.)"""
        fh = open(self.path, "rb")  # noqa: SIM115 - held until close()
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            fh.close()
            raise ConfigError(
                f"{self.path}: another sweep is writing to it now; wait for it to end "
                "(then --resume runs what it left)"
            ) from None
        self._lock = fh

    # --- creating and resuming ------------------------------------------------------

    @classmethod
    def create(
        cls, path: str | Path, meta: dict[str, str], points: Iterable[Any], *, force: bool = False
    ) -> ResultStore:
        """A new results file; an existing one is refused unless ``force`` (then replaced)."""
        p = Path(path)
        if p.is_dir():
            raise ConfigError(f"--out: {p} is a directory")
        if p.exists() or p.is_symlink():
            if not force:
                raise FileExistsError(
                    17, "results file exists (--resume to continue it, --force to replace it)", str(p)
                )
            if p.is_file():
                cls._check_unlocked(p)
            for suffix in ("", "-wal", "-shm"):
                Path(f"{p}{suffix}").unlink(missing_ok=True)
        p.parent.mkdir(parents=True, exist_ok=True)
        store = cls(p)
        store._take_lock()
        with store.db:
            store.db.executemany("INSERT INTO sweep VALUES (?, ?)", sorted(meta.items()))
            store.db.executemany(
                "INSERT INTO points VALUES (?, ?, ?, ?, ?)",
                [(pt.index, pt.grid, pt.draw, pt.seed, json.dumps(pt.params)) for pt in points],
            )
        return store

    @staticmethod
    def _check_unlocked(p: Path) -> None:
        with open(p, "rb") as fh:
            try:
                fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                raise ConfigError(f"{p}: another sweep is writing to it now; not replaced") from None
            fcntl.flock(fh.fileno(), fcntl.LOCK_UN)

    @classmethod
    def open_existing(cls, path: str | Path, lock: bool = False) -> ResultStore:
        """A results file written by ``ffotsmc sweep``. Anything else is refused before
        it is changed in any way: it is first looked at read-only (no table created,
        no switch to WAL). ``lock``: for writing (see :meth:`_take_lock`)."""
        p = Path(path)
        if not p.is_file():
            raise ConfigError(f"{p}: results file not found")
        _check_results_file(p)
        try:
            store = cls(p, lock=lock)
            store.meta()
        except sqlite3.DatabaseError as exc:
            raise ConfigError(f"{p}: not a sweep results file ({exc})") from None
        return store

    def meta(self) -> dict[str, str]:
        return dict(self.db.execute("SELECT key, value FROM sweep"))

    def set_meta(self, key: str, value: str) -> None:
        """Add or replace one entry of the ``sweep`` table (one committed transaction)."""
        with self.db:
            self.db.execute("INSERT OR REPLACE INTO sweep VALUES (?, ?)", (key, value))

    def done(self) -> set[tuple[int, str]]:
        return {(p, v) for p, v in self.db.execute("SELECT point, variant FROM runs")}

    # --- writing ---------------------------------------------------------------------

    def _ensure_columns(self, rows: Iterable[str]) -> None:
        for r in rows:
            if not _ROW.match(r):
                continue
            for col in (f"mae_{r}", f"max_{r}"):
                if col not in self._columns:
                    self.db.execute(f'ALTER TABLE runs ADD COLUMN "{col}" REAL')
                    self._columns.add(col)

    def add(self, row: dict[str, Any]) -> None:
        """Write one finished run (one committed transaction)."""
        mae: dict[str, float] = row.get("mae", {})
        peak: dict[str, float] = row.get("max_error", {})
        with self.db:
            self._ensure_columns([*mae, *peak])
            cols = {
                "point": row["point"],
                "variant": row["variant"],
                "seed": row["seed"],
                "status": row["status"],
                "reason": row.get("reason", ""),
                "samples": row.get("samples"),
                "planned": row.get("planned"),
                "wall_s": row.get("wall_s"),
                "log_path": row.get("log_path"),
                "attempts": row.get("attempts", 1),
                "worker": row.get("worker"),
                "finished_utc": datetime.now(UTC).isoformat(),
                "mae": json.dumps({k: _num(v) for k, v in mae.items()}),
                "max_error": json.dumps({k: _num(v) for k, v in peak.items()}),
                "metrics": json.dumps(row.get("metrics", {})),
            }
            cols.update({f"mae_{k}": _num(v) for k, v in mae.items() if _ROW.match(k)})
            cols.update({f"max_{k}": _num(v) for k, v in peak.items() if _ROW.match(k)})
            names = ", ".join(f'"{c}"' for c in cols)
            marks = ", ".join("?" for _ in cols)
            self.db.execute(f"INSERT OR REPLACE INTO runs ({names}) VALUES ({marks})", list(cols.values()))

    # --- reading -----------------------------------------------------------------------

    def points(self) -> list[dict[str, Any]]:
        return [
            {"point": p, "grid": g, "draw": d, "seed": s, "params": json.loads(params)}
            for p, g, d, s, params in self.db.execute("SELECT * FROM points ORDER BY point")
        ]

    def runs(self) -> list[dict[str, Any]]:
        cur = self.db.execute(
            "SELECT point, variant, seed, status, reason, samples, planned, wall_s, log_path, "
            "attempts, worker, mae, max_error, metrics FROM runs ORDER BY point, variant"
        )
        keys = [d[0] for d in cur.description]
        out = []
        for rec in cur:
            r = dict(zip(keys, rec, strict=True))
            r["mae"] = {k: (math.nan if v is None else v) for k, v in json.loads(r["mae"]).items()}
            r["max_error"] = {
                k: (math.nan if v is None else v) for k, v in json.loads(r["max_error"]).items()
            }
            r["metrics"] = _metrics(r["metrics"])
            out.append(r)
        return out

    def close(self) -> None:
        self.db.close()
        if self._lock is not None:
            self._lock.close()  # releases the flock
            self._lock = None


def _check_results_file(p: Path) -> None:
    """ConfigError unless ``p`` holds the three tables of a results file and a sweep
    fingerprint; the file is opened read-only, so a refused file is left as it was."""
    try:
        db = sqlite3.connect(f"{p.resolve().as_uri()}?mode=ro", uri=True, timeout=30)
    except sqlite3.Error as exc:
        raise ConfigError(f"{p}: not a sweep results file ({exc})") from None
    try:
        tables = {r[0] for r in db.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
        if not {"sweep", "points", "runs"} <= tables:
            raise ConfigError(f"{p}: not a sweep results file (no sweep, points and runs tables)")
        if db.execute("SELECT 1 FROM sweep WHERE key = 'fingerprint'").fetchone() is None:
            raise ConfigError(f"{p}: not a sweep results file (no sweep fingerprint)")
    except sqlite3.Error as exc:
        raise ConfigError(f"{p}: not a sweep results file ({exc})") from None
    finally:
        db.close()


def _num(v: Any) -> float | None:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def _metrics(text: str) -> dict[str, dict[str, float | None]]:
    """The ``metrics`` column: metric -> row -> value; "inf" (never settled) back to inf,
    anything that is not a number or null (a damaged file) to NaN."""
    try:
        doc = json.loads(text or "{}")
    except ValueError:
        return {}
    if not isinstance(doc, dict):
        return {}
    out: dict[str, dict[str, float | None]] = {}
    for m, rows in doc.items():
        if not isinstance(rows, dict):
            continue
        out[str(m)] = {
            str(r): (math.inf if v == "inf" else None if v is None else float(v) if _is_num(v) else math.nan)
            for r, v in rows.items()
        }
    return out


def _is_num(v: object) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)
