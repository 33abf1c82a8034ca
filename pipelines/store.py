"""What a run keeps on disk so that nothing finished is lost.

``DIR/.doeflow/points.jsonl``
    One line per simulated point, appended as each batch completes (handed to the operating
    system at once, so a crash or kill of doeflow loses nothing; fsynced once the points
    written since the last fsync took :data:`SYNC_AFTER_SECONDS` to simulate, and at the end
    of every stage, so a power cut loses at most about that much simulation work):
    ``{"key", "params", "metrics" | null, "error" | null, "seconds"}``.  The key is a hash
    of the simulator's settings and the point's parameters, so a point is never simulated
    twice for the same settings.  A torn last line (a kill mid-write) is ignored.
``DIR/.doeflow/state.json``
    The run's identity: study digest and text, MLflow run and experiment, status, attempts.
``DIR/.doeflow/lock``
    Held (``flock``) by the one ``doeflow run`` working in ``DIR``, with its process id.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from functools import lru_cache
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterable, Mapping, Sequence

import numpy as np

if TYPE_CHECKING:
    from doeflow.pipelines.executors import ChunkResult

__all__ = ["PointRecord", "PointStore", "RunState", "point_key", "point_keys", "matrix_keys", "atomic_write",
           "FolderLock", "SYNC_AFTER_SECONDS"]

#: Simulation seconds the store may hold unsynced.  An fsync costs a few milliseconds; one
#: per batch made the direct optimiser's ~100 small batches of a cheap model 0.3 s slower.
#: Points that take longer than this each are fsynced batch by batch.
SYNC_AFTER_SECONDS = 1.0


def _canonical(value: Any) -> Any:
    if isinstance(value, float):
        return float(repr(value)) if math.isfinite(value) else repr(value)
    if isinstance(value, Mapping):
        return {str(k): _canonical(v) for k, v in sorted(value.items())}
    if isinstance(value, (list, tuple)):
        return [_canonical(v) for v in value]
    return value


def point_key(settings: Mapping[str, Any], params: Mapping[str, float]) -> str:
    """A stable hash of simulator settings + full parameters."""
    payload = json.dumps({"settings": _canonical(settings), "params": _canonical(params)}, sort_keys=True)
    return hashlib.sha256(payload.encode()).hexdigest()[:32]


@lru_cache(maxsize=64)
def _template(names: tuple[str, ...]) -> str:
    """``json.dumps`` of a dict of finite floats with these keys, as a %-format (repr is JSON)."""
    return "{" + ", ".join(f"{_escaped(n)}: %r" for n in names) + "}"


def _escaped(name: str) -> str:
    """A name as JSON, inside a %-format (a ``%`` in a metric name is literal)."""
    return json.dumps(name).replace("%", "%%")


@lru_cache(maxsize=64)
def _metrics_template(names: tuple[str, ...]) -> str:
    """A JSON object of finite floats with these keys, as a %-format: 17 significant digits
    in exponent form read back to the same float (signed zeros too), and format faster
    than the shortest repr."""
    return "{" + ", ".join(f"{_escaped(n)}: %.16e" for n in names) + "}"


#: A finished point's JSON line around its metrics' JSON (%-formats: key and parameters' JSON, seconds).
_FINISHED_HEAD, _FINISHED_TAIL = '{"key": "%s", "params": %s, "metrics": ', ', "error": null, "seconds": %r}\n'


@lru_cache(maxsize=64)
def _finished_template(names: tuple[str, ...]) -> str:
    """:func:`_finished_line` of a point with these metrics as one %-format:
    ``template % (key, params_json, *metrics, seconds)``."""
    return _FINISHED_HEAD + _metrics_template(names) + _FINISHED_TAIL


@lru_cache(maxsize=64)
def _sorted_template(names: frozenset) -> tuple[tuple[str, ...], str]:
    ordered = tuple(sorted(names))
    return ordered, _template(ordered)


def point_keys(settings: Mapping[str, Any], rows: Iterable[Mapping[str, float]],
               texts: list[str] | None = None) -> list[str]:
    """:func:`point_key` of many rows of floats, with the settings encoded once (same keys).

    ``texts``, if given, receives each row's canonical JSON (the store writes it as is).
    """
    encoded = json.dumps(_canonical(settings), sort_keys=True)
    dumps, isfinite = json.dumps, math.isfinite
    keys = []
    for params in rows:
        values = params.values()
        if all(type(v) is float and isfinite(v) for v in values):
            names, template = _sorted_template(frozenset(params))
            text = template % tuple(params[n] for n in names)  # == json.dumps(params, sort_keys=True)
        else:
            text = dumps(_canonical(params), sort_keys=True)
        if texts is not None:
            texts.append(text)
        keys.append(_hash(text, encoded))
    return keys


def _hash(params_json: str, settings_json: str) -> str:
    """:func:`point_key` from the canonical JSON of the parameters and of the settings."""
    return hashlib.sha256(f'{{"params": {params_json}, "settings": {settings_json}}}'.encode()).hexdigest()[:32]


def matrix_keys(settings: Mapping[str, Any], names: Sequence[str], values: np.ndarray) -> tuple[list[str], list[str]]:
    """:func:`point_keys` of the rows of a finite float matrix with columns ``names``
    (the same keys), and each row's canonical JSON, without a dict per row."""
    order = sorted(range(len(names)), key=lambda j: names[j])
    template = _template(tuple(names[j] for j in order))
    encoded = json.dumps(_canonical(settings), sort_keys=True)
    texts = [template % tuple(row) for row in values[:, order].tolist()]
    return [_hash(text, encoded) for text in texts], texts


def atomic_write(path: Path, text: str) -> None:
    """Write a file so that readers see the old or the new content, never half of it."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


@dataclass(frozen=True)
class PointRecord:
    key: str
    params: dict[str, float]
    metrics: dict[str, float] | None
    error: str | None = None
    seconds: float = 0.0
    #: ``params`` as canonical JSON when already encoded (for the key): written as is.
    params_json: str | None = field(default=None, repr=False, compare=False)

    @property
    def ok(self) -> bool:
        return self.error is None and self.metrics is not None


class PointStore:
    """Append-only store of simulated points.

    In memory the finished points are kept compact: their metrics as rows of one float
    matrix per set of metric names, indexed by key (about 250 bytes a point, so a million
    points fit in a few hundred MB); their parameters stay in the file.  Failed points are
    kept whole (their parameters go into error messages).
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        self._index: dict[str, int] = {}  # key -> table id << 40 | row
        self._tables: list[_Table] = []
        self._table_of: dict[tuple[str, ...], int] = {}
        self._failed: dict[str, PointRecord] = {}
        self._unsynced = 0.0  # simulation seconds written since the last fsync
        self._dirty = False
        if path.exists():
            self._load()

    def _load(self) -> None:
        with self.path.open(encoding="utf-8") as fh:
            for line in fh:
                line = line.strip()
                if not line:
                    continue
                try:
                    record = PointRecord(**json.loads(line))
                except (json.JSONDecodeError, TypeError):
                    continue  # a line torn by a kill mid-write
                self._keep(record)

    def _keep(self, record: PointRecord) -> None:
        if not record.ok:
            self._failed[record.key] = record
            self._index.pop(record.key, None)
            return
        self._failed.pop(record.key, None)
        names = tuple(record.metrics)
        table = self._table_id(names)
        row = self._tables[table].append([record.metrics[n] for n in names], record.seconds)
        self._index[record.key] = (table << 40) | row

    def _table_id(self, names: tuple[str, ...]) -> int:
        """The matrix of the metrics ``names`` (made on first use)."""
        table = self._table_of.get(names)
        if table is None:
            table = self._table_of[names] = len(self._tables)
            self._tables.append(_Table(names))
        return table

    def keys(self) -> set[str]:
        """Every key with a record (finished or failed)."""
        return set(self._index) | set(self._failed)

    def get(self, key: str) -> PointRecord | None:
        """The record of ``key`` (a finished point's parameters are not kept in memory: ``{}``)."""
        packed = self._index.get(key)
        if packed is None:
            return self._failed.get(key)
        table = self._tables[packed >> 40]
        row = packed & ((1 << 40) - 1)
        return PointRecord(key, {}, dict(zip(table.names, table.data[row].tolist())), None, float(table.seconds[row]))

    def finished(self, key: str) -> bool:
        return key in self._index

    def metrics(self, keys: list[str], names: list[str]) -> np.ndarray:
        """Metrics ``names`` of finished ``keys`` as a float matrix (NaN where a key is not finished)."""
        out = np.full((len(keys), len(names)), np.nan)
        packed = np.array([self._index.get(k, -1) for k in keys], dtype=np.int64)
        found = packed >= 0
        tables = packed >> 40
        rows = packed & ((1 << 40) - 1)
        for t in np.unique(tables[found]):
            table = self._tables[int(t)]
            where = found & (tables == t)
            for j, name in enumerate(names):
                column = table.column(name)
                if column is not None:
                    out[where, j] = table.data[rows[where], column]
        return out

    def add(self, records: Iterable[PointRecord]) -> None:
        """Append ``records`` to the file (with the operating system when this returns; see
        :meth:`sync`), then keep them."""
        records = list(records)
        if not records:
            return
        self._write([_line(r) for r in records], sum(r.seconds for r in records))
        for record in records:
            self._keep(record)

    def _write(self, lines: list[str], seconds: float) -> None:
        """Append ``lines`` (points that took ``seconds`` to simulate); fsync when the
        unsynced points are worth :data:`SYNC_AFTER_SECONDS` of simulation."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._unsynced += seconds
        with self.path.open("a", encoding="utf-8") as fh:
            fh.write("".join(lines))
        self._dirty = True
        if self._unsynced >= SYNC_AFTER_SECONDS:
            self.sync()

    def sync(self) -> None:
        """fsync what was written since the last fsync (the runner calls it after every stage)."""
        if not self._dirty:
            return
        with self.path.open("a", encoding="utf-8") as fh:
            os.fsync(fh.fileno())
        self._unsynced, self._dirty = 0.0, False

    def add_chunk(self, keys: Sequence[str], texts: Sequence[str], result: ChunkResult,
                  params_of: Callable[[int], dict[str, float]]) -> None:
        """Append a task's :class:`ChunkResult` (point ``i`` is ``keys[i]``, its parameters'
        JSON ``texts[i]``), written as :meth:`add` writes, then keep it; ``params_of(i)`` gives the parameters of
        the points kept whole (failed ones)."""
        finished = np.array([e is None for e in result.errors], dtype=bool)
        if result.names:
            regular = finished & np.isfinite(result.values).all(axis=1)
        else:
            regular = np.zeros(len(keys), dtype=bool)
        rows = np.flatnonzero(regular)
        template = _finished_template(result.names)
        values = result.values[rows]
        seconds = result.seconds[rows]
        lines = [template % (keys[i], texts[i], *row, s)
                 for i, row, s in zip(rows.tolist(), values.tolist(), seconds.tolist())]
        others = [PointRecord(keys[i], params_of(i), result.metrics(i), result.errors[i], float(result.seconds[i]),
                              params_json=texts[i]) for i in np.flatnonzero(~regular).tolist()]
        lines += [_line(r) for r in others]
        if not lines:
            return
        self._write(lines, float(result.seconds.sum()))
        if len(rows):
            table = self._table_id(result.names)
            base = (table << 40) | self._tables[table].extend(values, seconds)
            ok_keys = [keys[i] for i in rows.tolist()]
            self._index.update(zip(ok_keys, range(base, base + len(rows))))
            if self._failed:  # a point that failed before and now finished
                for key in ok_keys:
                    self._failed.pop(key, None)
        for record in others:
            self._keep(record)

    def __len__(self) -> int:
        return len(self._index) + len(self._failed)


def _finished_line(key: str, params_json: str, metrics_json: str, seconds: float) -> str:
    """The JSON line of a finished point from its parameters' and metrics' JSON."""
    return (_FINISHED_HEAD + "%s" + _FINISHED_TAIL) % (key, params_json, metrics_json, float(seconds))


def _line(record: PointRecord) -> str:
    """One JSON line; the parameters' JSON is reused when the key's encoding made it, and
    finite metrics are formatted as :meth:`PointStore.add_chunk` does."""
    metrics = record.metrics
    if record.params_json is not None and record.error is None and metrics is not None:
        values = tuple(metrics.values())
        if all(type(v) is float and math.isfinite(v) for v in values):
            text = _metrics_template(tuple(metrics)) % values
        else:
            text = json.dumps(metrics, allow_nan=True)
        return _finished_line(record.key, record.params_json, text, record.seconds)
    return json.dumps({"key": record.key, "params": record.params, "metrics": metrics, "error": record.error,
                       "seconds": record.seconds}, allow_nan=True) + "\n"


class _Table:
    """Rows of metrics with the same names, in a matrix grown by doubling."""

    def __init__(self, names: tuple[str, ...]) -> None:
        self.names = names
        self._columns = {n: i for i, n in enumerate(names)}
        self.data = np.empty((64, len(names)))
        self.seconds = np.empty(64)
        self.n = 0

    def column(self, name: str) -> int | None:
        return self._columns.get(name)

    def _reserve(self, n: int) -> None:
        """Room for ``n`` more rows (the capacity doubles)."""
        while self.n + n > len(self.data):
            self.data = np.concatenate([self.data, np.empty_like(self.data)])
            self.seconds = np.concatenate([self.seconds, np.empty_like(self.seconds)])

    def extend(self, values: np.ndarray, seconds: np.ndarray) -> int:
        """Rows ``values``; the index of the first."""
        self._reserve(len(values))
        first = self.n
        self.data[first:first + len(values)] = values
        self.seconds[first:first + len(values)] = seconds
        self.n += len(values)
        return first

    def append(self, values, seconds: float) -> int:
        """One row (a point read back from the file); its index."""
        self._reserve(1)
        self.data[self.n] = values
        self.seconds[self.n] = seconds
        self.n += 1
        return self.n - 1


@dataclass
class RunState:
    """The identity of a run in an output folder."""

    study_name: str
    study_digest: str
    study_text: str
    status: str = "RUNNING"
    tracking_uri: str | None = None
    experiment_id: str | None = None
    run_id: str | None = None
    attempts: list[dict[str, Any]] = field(default_factory=list)
    model_source: str | None = None  # the model's source hash (python: backends), to detect edits
    #: What identifies the model's code in its settings (source or FMU hash, doeflow's version
    #: for built-in models): a resume after a change of any of them reuses no stored point.
    model_identity: dict[str, str] | None = None

    @classmethod
    def load(cls, path: Path) -> RunState | None:
        if not path.exists():
            return None
        try:
            return cls(**json.loads(path.read_text(encoding="utf-8")))
        except (json.JSONDecodeError, TypeError):
            return None

    def save(self, path: Path) -> None:
        atomic_write(path, json.dumps(asdict(self), indent=2))


#: Descriptors of the folder locks this process holds: a forked child (a figure or
#: simulation worker) closes its copies, so that only the run itself holds the lock and a
#: killed run's folder is free as soon as it is gone, whatever its workers still do.
_HELD: set[int] = set()


def _drop_in_child() -> None:
    for fd in _HELD:
        try:
            os.close(fd)  # the parent's descriptor keeps the lock
        except OSError:
            pass
    _HELD.clear()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_drop_in_child)


class FolderLock:
    """The exclusive right to run in an output folder, held until :meth:`release` (or the
    process ends, however it ends: the kernel drops the lock with the file descriptor).

    Two studies started at once into one folder would append to one point store and write
    over each other's state and results; the second to take the lock is told who holds it.
    """

    def __init__(self, fd: int, path: Path) -> None:
        self._fd: int | None = fd
        self.path = path

    @classmethod
    def take(cls, state_dir: Path) -> "FolderLock | str | None":
        """The lock; or the holder's process id (as text, possibly empty) when another process
        holds it; or None where locks are not supported (no ``fcntl``, a file system without locks)."""
        try:
            import fcntl
        except ImportError:  # not POSIX: no lock (one study per folder is then up to the user)
            return None
        path = state_dir / "lock"
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.read(fd, 32).decode(errors="replace").strip()
            os.close(fd)
            return holder
        except OSError:  # a file system without locks
            os.close(fd)
            return None
        os.ftruncate(fd, 0)
        os.write(fd, str(os.getpid()).encode())
        _HELD.add(fd)
        return cls(fd, path)

    @staticmethod
    def held_elsewhere(flag: str, folder: Path, holder: str) -> str:
        """The message for a folder whose lock another process holds (``holder``, from :meth:`take`)."""
        process = f" (process {holder})" if holder else ""
        return f"{flag}: {folder} is in use by another doeflow run{process}; wait for it to end, or choose another --out"

    def release(self) -> None:
        if self._fd is not None:
            _HELD.discard(self._fd)
            os.close(self._fd)  # closing drops the flock
            self._fd = None
