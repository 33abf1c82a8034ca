"""What a run keeps on disk so that nothing finished is lost.

``DIR/.doeflow/points.jsonl``
    One line per simulated point, appended (and fsynced) as each batch completes:
    ``{"key", "params", "metrics" | null, "error" | null, "seconds"}``.  The key is a hash
    of the simulator's settings and the point's parameters, so a point is never simulated
    twice for the same settings.  A torn last line (a kill mid-write) is ignored.
``DIR/.doeflow/state.json``
    The run's identity: study digest and text, MLflow run and experiment, status, attempts.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping

__all__ = ["PointRecord", "PointStore", "RunState", "point_key", "atomic_write"]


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

    @property
    def ok(self) -> bool:
        return self.error is None and self.metrics is not None


class PointStore:
    """Append-only store of simulated points."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.records: dict[str, PointRecord] = {}
        if path.exists():
            self._load()

    def _load(self) -> None:
        with self.path.open(encoding="utf-8") as fh:
            for line in fh:
                line = line.strip()
                if not line:
                    continue
                try:
                    data = json.loads(line)
                    record = PointRecord(**data)
                except (json.JSONDecodeError, TypeError):
                    continue  # a line torn by a kill mid-write
                self.records[record.key] = record

    def get(self, key: str) -> PointRecord | None:
        return self.records.get(key)

    def finished(self, key: str) -> bool:
        record = self.records.get(key)
        return record is not None and record.ok

    def add(self, records: Iterable[PointRecord]) -> None:
        records = list(records)
        if not records:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with self.path.open("a", encoding="utf-8") as fh:
            for record in records:
                fh.write(json.dumps(asdict(record), allow_nan=True) + "\n")
                self.records[record.key] = record
            fh.flush()
            os.fsync(fh.fileno())

    def __len__(self) -> int:
        return len(self.records)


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
