"""The point store: compact in memory, JSON lines on disk, the same keys as ever, and the
streamed simulation of a large design."""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pytest

from doeflow.pipelines.executors import make_executor
from doeflow.pipelines.simulation import SimulationService
from doeflow.pipelines.stages.base import variant_of
from doeflow.pipelines.store import PointRecord, PointStore, matrix_keys, point_key, point_keys
from doeflow.simulators import QuarterCar


def test_many_keys_equal_one_key_at_a_time():
    settings = {"model": "quarter-car", "road": {"kind": "half-sine", "height": 0.05}, "t_end": 5.0}
    rng = np.random.default_rng(0)
    rows = [{"k": float(v), "c": float(w), "b": -0.0} for v, w in rng.uniform(-1e6, 1e6, (50, 2))]
    rows.append({"k": float("inf"), "c": 1.0, "b": 2.0})  # the slow path
    texts: list[str] = []
    assert point_keys(settings, rows, texts) == [point_key(settings, r) for r in rows]
    assert [json.loads(t) for t in texts[:-1]] == rows[:-1]
    # A matrix's rows (columns in any order) have the keys of the same rows as dicts.
    matrix = np.array([[r["c"], r["b"], r["k"]] for r in rows[:-1]])
    keys, matrix_texts = matrix_keys(settings, ["c", "b", "k"], matrix)
    assert keys == [point_key(settings, r) for r in rows[:-1]] and matrix_texts == texts[:-1]


def test_the_store_round_trips_through_its_file(tmp_path):
    path = tmp_path / "points.jsonl"
    store = PointStore(path)
    ok = [PointRecord(f"k{i}", {"x": float(i)}, {"f": i / 3, "g": -float(i)}, None, 0.5,
                      params_json=json.dumps({"x": float(i)})) for i in range(5)]
    other = PointRecord("odd", {"x": 9.0}, {"h": 1.25}, None, 0.1)  # another set of metric names
    failed = PointRecord("bad", {"x": 7.0}, None, "diverged", 0.2)
    store.add(ok + [other, failed])
    # An old line (written field by field, parameters unsorted) still loads.
    with path.open("a") as fh:
        fh.write(json.dumps({"key": "old", "params": {"y": 1.0, "x": 2.0}, "metrics": {"f": 4.0, "g": 5.0},
                             "error": None, "seconds": 0.0}) + "\n")
        fh.write('{"key": "torn", "par')  # a kill mid-write
    again = PointStore(path)
    assert len(again) == 8 and again.keys() == {f"k{i}" for i in range(5)} | {"odd", "bad", "old"}
    for record in ok:
        got = again.get(record.key)
        assert got.ok and got.metrics == record.metrics and got.seconds == 0.5
    assert again.get("odd").metrics == {"h": 1.25}
    assert not again.finished("bad") and again.get("bad").params == {"x": 7.0}
    assert again.get("bad").error == "diverged"
    matrix = again.metrics(["k3", "bad", "odd", "old"], ["g", "f"])
    np.testing.assert_array_equal(matrix[0], [-3.0, 1.0])
    assert np.isnan(matrix[1]).all() and np.isnan(matrix[2]).all()
    np.testing.assert_array_equal(matrix[3], [5.0, 4.0])


def test_streamed_simulation_equals_the_simulator_and_resumes_from_the_store(tmp_path):
    car = QuarterCar(layout="parallel", t_end=2.0, dt=0.002)
    rng = np.random.default_rng(3)
    n = 5000
    table = pd.DataFrame({"k": rng.uniform(18000, 30000, n), "c": rng.uniform(600, 1800, n),
                          "b": rng.uniform(5, 35, n)})
    variant = variant_of(car, {"layout": "parallel", "t_end": 2.0, "dt": 0.002})
    with make_executor("serial") as executor:
        service = SimulationService(PointStore(tmp_path / "points.jsonl"), executor)
        metrics, errors = service.run_table(variant, table, {"kt": 70000.0}, "test", chunk=1500)
        assert not any(errors) and service.counts["simulated"] == n
        expected = car.simulate_many(table.assign(kt=70000.0))
        np.testing.assert_allclose(metrics[expected.columns].to_numpy(), expected.to_numpy(), rtol=1e-12)
        again = SimulationService(PointStore(tmp_path / "points.jsonl"), executor)
        second, _ = again.run_table(variant, table, {"kt": 70000.0}, "test")
        assert again.counts["simulated"] == 0 and again.counts["cached"] == n
        np.testing.assert_array_equal(second.to_numpy(), metrics.to_numpy())  # the file keeps every bit
        # A point streamed as a matrix row is the same point as its dict elsewhere in a study.
        (record,) = again.run(variant, [{**table.iloc[7].to_dict(), "kt": 70000.0}], "test")
        assert again.counts["simulated"] == 0 and record.metrics == pytest.approx(metrics.iloc[7].to_dict(), rel=0)
        # A stored point asked for twice was taken from the store once: `cached` counts points.
        assert again.counts["cached"] == n and again.counts["reused"] == 1
    assert sum(1 for _ in (tmp_path / "points.jsonl").open()) == n


def test_a_chunk_result_is_stored_row_by_row_as_records_would_be(tmp_path):
    from doeflow.pipelines.executors import ChunkResult

    nan = float("nan")
    result = ChunkResult(("f", "g"), np.array([[0.1, 1e-300], [nan, nan], [2.5, nan], [-0.0, 3.0]]),
                         (None, "diverged", None, None), np.array([0.5, 0.25, 0.125, 1.0]))
    keys, texts = ["a", "b", "c", "d"], [json.dumps({"x": float(i)}) for i in range(4)]
    store = PointStore(tmp_path / "points.jsonl")
    store.add_chunk(keys, texts, result, lambda i: {"x": float(i)})
    for again in (store, PointStore(tmp_path / "points.jsonl")):  # in memory, and read back from the file
        assert again.get("a").metrics == {"f": 0.1, "g": 1e-300} and again.get("a").seconds == 0.5
        assert not again.finished("b") and again.get("b").error == "diverged" and again.get("b").params == {"x": 1.0}
        assert again.get("c").metrics == {"f": 2.5}  # a model that did not report g for this point
        d = again.get("d").metrics
        assert d == {"f": 0.0, "g": 3.0} and math.copysign(1.0, d["f"]) == -1.0
    assert [json.loads(line)["key"] for line in (tmp_path / "points.jsonl").open()] == ["a", "d", "b", "c"]
    # A "%" in a name is a character, not a format (metrics and parameters alike).
    odd = ChunkResult(("share_%", "f"), np.array([[0.5, 1.0]]), (None,), np.array([0.1]))
    keys, texts = matrix_keys({}, ["x%d"], np.array([[2.0]]))
    assert keys == [point_key({}, {"x%d": 2.0})] and json.loads(texts[0]) == {"x%d": 2.0}
    store.add_chunk(keys, texts, odd, lambda i: {"x%d": 2.0})
    assert PointStore(tmp_path / "points.jsonl").get(keys[0]).metrics == {"share_%": 0.5, "f": 1.0}


def test_cheap_points_are_fsynced_together_and_expensive_ones_batch_by_batch(tmp_path, monkeypatch):
    from doeflow.pipelines import store as store_module
    from doeflow.pipelines.executors import ChunkResult

    synced: list[int] = []
    real_fsync = store_module.os.fsync
    monkeypatch.setattr(store_module.os, "fsync", lambda fd: (synced.append(fd), real_fsync(fd))[1])
    path = tmp_path / "points.jsonl"
    store = PointStore(path)

    def chunk(i: int, seconds: float) -> None:
        result = ChunkResult(("f",), np.array([[float(i)]]), (None,), np.array([seconds]))
        store.add_chunk([f"k{i}"], [json.dumps({"x": float(i)})], result, lambda _: {"x": float(i)})

    cheap = store_module.SYNC_AFTER_SECONDS / 8
    for i in range(7):  # 7/8 of the allowance: written, not yet fsynced
        chunk(i, cheap)
    assert synced == []
    # Each chunk is with the operating system at once: a killed doeflow loses none of them.
    assert PointStore(path).keys() == {f"k{i}" for i in range(7)}
    chunk(7, cheap)  # the allowance reached
    assert len(synced) == 1
    store.sync()  # nothing new since: no fsync
    assert len(synced) == 1
    chunk(8, cheap)
    store.sync()  # the end of a stage
    assert len(synced) == 2
    for i in range(9, 12):  # points that cost more than the allowance each
        chunk(i, 2 * store_module.SYNC_AFTER_SECONDS)
    assert len(synced) == 5
    store.add([PointRecord("slow-failure", {"x": 0.0}, None, "diverged", store_module.SYNC_AFTER_SECONDS)])
    assert len(synced) == 6 and not PointStore(path).finished("slow-failure")
