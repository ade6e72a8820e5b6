"""loopgap.executors: ingest and recompute on a Dask cluster give the local executor's results, a dead worker
costs a retry, not the run, and a cluster that cannot do the work is one line.

One ``distributed.LocalCluster`` per module (two worker processes on 127.0.0.1, started here), with
``allowed-failures = 1``: a task is rescheduled after its worker's first death and fails after the second, so
that giving up is tested in two worker restarts, not four. The logs are the real simulator's (four detector
profiles on two short routes, as tests/batch uses) plus one corrupt file, which both executors must quarantine alike.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import shutil
import signal
import socket
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import cloudpickle
import dask
import pytest
from click.testing import CliRunner
from distributed import Client, LocalCluster

from loopgap import executors
from loopgap.cli import cli
from loopgap.config import AppConfig, CorrelateConfig, ExecutorConfig, config_from_dict
from loopgap.errors import ConfigError, ExecutorError, StoreError
from loopgap.executors import RETRIES, WorkerDied, open_executor
from loopgap.ingest import IngestReport, ingest_paths
from loopgap.ingest.workers import _init_worker
from loopgap.pipeline.plan import STAGES
from loopgap.pipeline.runner import RecomputeReport, recompute
from loopgap.store import open_store
from loopgap.store.layout import table_files
from loopgap.store.manifest import DerivedState, Manifest
from loopgap.store.schemas import DERIVED_TABLES, TABLES

# The helpers below run on the cluster's workers, which cannot import this file (pytest imports it by path).
cloudpickle.register_pickle_by_value(sys.modules[__name__])

MODELS = "pointpillars@72h,second@72h,pvrcnn@72h,centerpoint@72h"
CFG = AppConfig(correlate=CorrelateConfig(n_resamples=100))


@pytest.fixture(scope="module")
def cluster() -> Iterator[LocalCluster]:
    with dask.config.set({"distributed.scheduler.allowed-failures": 1}), \
            LocalCluster(n_workers=2, processes=True, threads_per_worker=1, dashboard_address=":0",
                         host="127.0.0.1") as c:
        yield c


@pytest.fixture
def client(cluster: LocalCluster) -> Iterator[Client]:
    """A client of the cluster, after both workers are up (a test may have killed one)."""
    with Client(cluster.scheduler_address, set_as_default=False) as c:
        c.wait_for_workers(2, timeout=180)  # a worker killed by the previous test restarts slowly on a loaded machine
        yield c


@pytest.fixture
def dask_cfg(cluster: LocalCluster) -> AppConfig:
    return dataclasses.replace(CFG, executor=ExecutorConfig(kind="dask", scheduler=cluster.scheduler_address))


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory, simulated_logs: Callable[..., Path]) -> Path:
    # The study tests/batch uses too (simulated once per session), copied: a corrupt log is added to it.
    base = Path(shutil.copytree(simulated_logs(models=MODELS, routes=2, route_length_m=200, seed=5),
                                tmp_path_factory.mktemp("executor_logs") / "logs"))
    # MCAP's magic, then garbage: a corrupt log, quarantined by the worker that reads it.
    (base / "corrupt.mcap").write_bytes(b"\x89MCAP0\r\n" + bytes(range(256)) * 8)
    return base


def _run(logs: Path, store: Path, cfg: AppConfig, jobs: int, **kill: Any) -> tuple[IngestReport, RecomputeReport]:
    ingested = ingest_paths([logs], store, jobs=jobs, executor=cfg.executor, progress=kill.get("ingest"))
    return ingested, recompute(store, cfg, jobs=jobs, progress=kill.get("recompute"))


def _snapshot(root: Path) -> dict[str, Any]:
    """What the executor must not change: every table's rows, the derived tables' files byte for byte, the
    manifest's entries and the derived state's fingerprints."""
    store = open_store(root)
    rows = {}
    for table in TABLES:
        # ingested_at is the wall clock of the ingest (it differs between two runs on one executor too).
        frame = store.table(table).collect()
        frame = frame.drop("ingested_at") if "ingested_at" in frame.columns else frame
        rows[table] = sorted(map(repr, frame.rows()))
    derived = {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
               for t in DERIVED_TABLES for p in table_files(root, t)}
    entries = {e.source_id: (e.path, e.status, e.error, e.rows, e.parts) for e in Manifest(root).entries.values()}
    fingerprints = {s.name: DerivedState(root).read(s.name) for s in STAGES}
    return {"rows": rows, "derived": derived, "manifest": entries, "fingerprints": fingerprints}


def _outcomes(report: IngestReport) -> list[tuple[str, str, str, str]]:
    return sorted((f.path, f.action, f.status, f.error) for f in report.files)


@pytest.fixture(scope="module")
def local(logs: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[IngestReport, dict[str, Any]]:
    """The reference: ingest and recompute with the local executor, in this process (jobs=1)."""
    store = tmp_path_factory.mktemp("local") / "store"
    ingested, rc = _run(logs, store, CFG, jobs=1)
    assert ingested.quarantined == 1 and rc.computed == 8 and rc.correlations > 0
    return ingested, _snapshot(store)


def _tasks(cluster: LocalCluster, prefix: str) -> int:
    """Tasks of this name the scheduler has seen start on a worker (each attempt counts)."""
    return sum(1 for entry in cluster.scheduler.transition_log
               if str(entry[0]).startswith(f"loopgap-{prefix}-") and entry[2] == "processing")


@pytest.mark.slow  # the simulated study, ingested and recomputed twice (about 25 s on two cores)
def test_dask_results_are_the_local_executors(cluster: LocalCluster, client: Client, dask_cfg: AppConfig,
                                              logs: Path, local: tuple[IngestReport, dict[str, Any]],
                                              tmp_path: Path) -> None:
    files, batches = _tasks(cluster, "_process_in_worker"), _tasks(cluster, "_run_batch")
    # jobs=1: on a cluster the work still goes to its workers (they decide the parallelism).
    ingested, rc = _run(logs, tmp_path / "store", dask_cfg, jobs=1)
    assert _tasks(cluster, "_process_in_worker") - files == 9  # eight logs and the corrupt one, once each
    assert _tasks(cluster, "_run_batch") - batches >= 2
    assert ingested.quarantined == 1 and rc.computed == 8
    assert _outcomes(ingested) == _outcomes(local[0])
    snapshot = _snapshot(tmp_path / "store")
    assert snapshot["rows"]["correlations"] and snapshot["derived"]
    assert snapshot == local[1]


def _kill_busy_worker(cluster: LocalCluster, client: Client) -> str:
    """SIGKILL a worker process that is running a task now (its nanny starts a new one)."""
    pids = client.run(os.getpid)
    busy = [w for w, ws in list(cluster.scheduler.workers.items()) if ws.processing]
    victim = busy[0] if busy else sorted(pids)[0]
    os.kill(pids[victim], signal.SIGKILL)
    return victim


def _rescheduled(cluster: LocalCluster, prefix: str) -> int:
    """Tasks of this name that started more than once (their worker died under them)."""
    starts: dict[str, int] = {}
    for entry in cluster.scheduler.transition_log:
        if str(entry[0]).startswith(f"loopgap-{prefix}-") and entry[2] == "processing":
            starts[entry[0]] = starts.get(entry[0], 0) + 1
    return sum(n > 1 for n in starts.values())


@pytest.mark.slow  # the simulated study, ingested and recomputed twice (about 25 s on two cores)
def test_a_worker_killed_mid_run_costs_a_retry_not_the_run(cluster: LocalCluster, client: Client,
                                                           dask_cfg: AppConfig, logs: Path,
                                                           local: tuple[IngestReport, dict[str, Any]],
                                                           tmp_path: Path) -> None:
    killed: list[str] = []

    def kill_once(step: str) -> Any:
        def progress(done: int, *_: Any) -> None:
            if done == 1 and len(killed) == ("ingest", "recompute").index(step):
                killed.append(_kill_busy_worker(cluster, client))
        return progress

    before = _rescheduled(cluster, "_process_in_worker") + _rescheduled(cluster, "_run_batch")
    ingested, rc = _run(logs, tmp_path / "store", dask_cfg, jobs=2, ingest=kill_once("ingest"),
                        recompute=kill_once("recompute"))
    assert len(killed) == 2
    assert _rescheduled(cluster, "_process_in_worker") + _rescheduled(cluster, "_run_batch") > before
    assert _outcomes(ingested) == _outcomes(local[0]) and rc.computed == 8
    assert _snapshot(tmp_path / "store") == local[1]
    # Nothing left to do: what the dead workers had half-written was redone and committed once (their staged
    # temporaries are what the next run heals). A quarantined file is read again by every run, as locally.
    client.wait_for_workers(2, timeout=60)
    again, rc2 = _run(logs, tmp_path / "store", dask_cfg, jobs=2)
    assert again.count("skipped") == 8 and again.quarantined == 1 and rc2.computed == 0


def _attempt(marker: str) -> int:
    """Count this attempt in ``marker``; returns the count."""
    with open(marker, "a") as fh:
        fh.write(".")
    return len(Path(marker).read_text())


def _die_first(marker: str) -> int:
    if _attempt(marker) == 1:
        os._exit(1)  # the worker process dies under its task, as under the OOM killer
    return len(Path(marker).read_text())


def _die_always(marker: str) -> int:
    _attempt(marker)
    os._exit(1)


def _terminal(marker: str) -> int:
    _attempt(marker)
    raise StoreError(marker, "bad input: retrying cannot help")


def _transient(marker: str) -> int:
    if _attempt(marker) == 1:
        raise OSError("stale NFS file handle")
    return len(Path(marker).read_text())


def _never(marker: str) -> int:
    _attempt(marker)
    raise OSError("the share is gone")


def test_terminal_errors_are_not_retried_transient_ones_are(client: Client, dask_cfg: AppConfig,
                                                            tmp_path: Path) -> None:
    with open_executor(dask_cfg.executor, 1) as pool:
        marks = {name: str(tmp_path / name) for name in ("terminal", "transient", "never")}
        with pytest.raises(StoreError) as info:
            pool.executor.submit(_terminal, marks["terminal"]).result()
        # Rebuilt as itself, with its fields, from one attempt.
        assert str(info.value) == f"store {marks['terminal']}: bad input: retrying cannot help"
        assert info.value.problem == "bad input: retrying cannot help"
        assert Path(marks["terminal"]).read_text() == "."
        assert pool.executor.submit(_transient, marks["transient"]).result() == 2
        with pytest.raises(OSError, match="the share is gone"):
            pool.executor.submit(_never, marks["never"]).result()
        assert len(Path(marks["never"]).read_text()) == RETRIES + 1


def test_a_task_whose_worker_dies_is_rescheduled_until_it_took_too_many(client: Client, dask_cfg: AppConfig,
                                                                        tmp_path: Path) -> None:
    with open_executor(dask_cfg.executor, 1) as pool:
        assert pool.executor.submit(_die_first, str(tmp_path / "first")).result() == 2
        client.wait_for_workers(2, timeout=60)
        with pytest.raises(WorkerDied) as info:
            pool.executor.submit(_die_always, str(tmp_path / "always")).result()
    # allowed-failures = 1: two workers died under it, then the scheduler gave up.
    assert len((tmp_path / "always").read_text()) == 2
    assert str(info.value).startswith(f"dask scheduler {dask_cfg.executor.scheduler}: 2 workers died running one "
                                      "task (the last tcp://127.0.0.1:") and "\n" not in str(info.value)


def _known() -> frozenset[str]:
    from loopgap.ingest import workers

    return workers._KNOWN


def test_each_run_gets_its_own_initializer_on_shared_workers(client: Client, dask_cfg: AppConfig) -> None:
    with open_executor(dask_cfg.executor, 1, initializer=_init_worker, initargs=(frozenset({"a"}),)) as one, \
            open_executor(dask_cfg.executor, 1, initializer=_init_worker, initargs=(frozenset({"b"}),)) as two:
        for pool, want in ((one, {"a"}), (two, {"b"}), (one, {"a"}), (two, {"b"})):
            assert {pool.executor.submit(_known).result() for _ in range(4)} == {frozenset(want)}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_an_unreachable_scheduler_is_one_line(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    logs = tmp_path / "in"
    logs.mkdir()
    (logs / "a.mcap").write_bytes(b"\x89MCAP0\r\n")  # something to convert, so that the executor is opened
    monkeypatch.setattr(executors, "CONNECT_TIMEOUT_S", 1.0)
    address = f"tcp://127.0.0.1:{_free_port()}"
    with pytest.raises(ExecutorError) as info, open_executor(ExecutorConfig(kind="dask", scheduler=address), 1):
        pass
    assert str(info.value).startswith(f"dask scheduler {address}: cannot connect") and "\n" not in str(info.value)
    res = CliRunner().invoke(cli, ["ingest", str(logs), "--store", str(tmp_path / "s"), "--executor", "dask",
                                   "--scheduler", address])
    assert res.exit_code == 1
    assert res.output.startswith(f"loopgap: error: dask scheduler {address}: cannot connect")
    assert res.output.count("\n") == 1


def test_workers_must_see_the_store(dask_cfg: AppConfig, tmp_path: Path) -> None:
    with pytest.raises(ExecutorError, match=r"does not see the store at .*nowhere; every worker must reach it at "
                                            r"the same path"), \
            open_executor(dask_cfg.executor, 1, root=tmp_path / "nowhere"):
        pass


def test_dask_needs_a_scheduler_and_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    with pytest.raises(ConfigError, match=r"needs the scheduler's address: --scheduler"), \
            open_executor(ExecutorConfig(kind="dask"), 1):
        pass
    monkeypatch.setitem(sys.modules, "distributed", None)  # what `import distributed` does when not installed
    with pytest.raises(ConfigError, match=r"pip install 'loopgap\[dask\]'"), \
            open_executor(ExecutorConfig(kind="dask", scheduler="tcp://127.0.0.1:8786"), 1):
        pass


# --- configuration and the CLI's options ----------------------------------------------------------------


def test_executor_section(monkeypatch: pytest.MonkeyPatch) -> None:
    assert AppConfig().executor == ExecutorConfig(kind="local", scheduler="")
    loaded = config_from_dict({"executor": {"kind": "dask", "scheduler": "tcp://10.0.0.5:8786"}}, "x.toml")
    assert loaded.config.executor == ExecutorConfig(kind="dask", scheduler="tcp://10.0.0.5:8786")
    monkeypatch.setenv("LOOPGAP_DASK_SCHEDULER", "tcp://sched:8786")
    # The environment fills an empty address; one the file names wins.
    filled = config_from_dict({"executor": {"kind": "dask"}})
    assert filled.config.executor.scheduler == "tcp://sched:8786"
    assert filled.sources["executor.scheduler"] == "$LOOPGAP_DASK_SCHEDULER"
    kept = config_from_dict({"executor": {"scheduler": "tcp://mine:1"}}, "x.toml")
    assert kept.config.executor.scheduler == "tcp://mine:1" and kept.sources["executor.scheduler"] == "x.toml"
    monkeypatch.setenv("LOOPGAP_DASK_SCHEDULER", "sched:8786")
    with pytest.raises(ConfigError, match=r"^\$LOOPGAP_DASK_SCHEDULER: config key 'executor.scheduler': scheduler "
                                          r"must be an address such as tcp://HOST:8786"):
        config_from_dict({})


@pytest.mark.parametrize(("section", "message"), [
    ({"kind": "spark"}, "config key 'executor': kind must be one of 'local', 'dask', got 'spark'"),
    ({"scheduler": "10.0.0.5:8786"}, "scheduler must be an address such as tcp://HOST:8786"),
    ({"scheduler": "tcp://10.0.0.5"}, "got 'tcp://10.0.0.5'"),
    ({"scheduler": "tcp://:8786"}, "got 'tcp://:8786'"),
    ({"scheduler": "tcp://h:99999"}, "got 'tcp://h:99999'"),
    ({"scheduler": 8786}, "config key 'executor.scheduler': expected str"),
])
def test_bad_executor_settings_are_one_line(monkeypatch: pytest.MonkeyPatch, section: dict[str, Any],
                                            message: str) -> None:
    monkeypatch.delenv("LOOPGAP_DASK_SCHEDULER", raising=False)
    with pytest.raises(ConfigError) as info:
        config_from_dict({"executor": section}, "x.toml")
    assert message in str(info.value) and str(info.value).startswith("x.toml: ") and "\n" not in str(info.value)


@pytest.mark.parametrize("command", ["ingest", "recompute"])
def test_cli_options_are_checked(command: str, tmp_path: Path) -> None:
    args = [command, str(tmp_path)] if command == "ingest" else [command, "--store", str(tmp_path)]
    runner = CliRunner()
    local = runner.invoke(cli, [*args, "--scheduler", "tcp://127.0.0.1:8786"])
    assert local.exit_code == 2 and "--scheduler is only for --executor dask" in local.output
    bad = runner.invoke(cli, [*args, "--executor", "dask", "--scheduler", "localhost"])
    assert bad.exit_code == 2 and "an address such as tcp://HOST:8786" in bad.output
    kind = runner.invoke(cli, [*args, "--executor", "spark"])
    assert kind.exit_code == 2 and "'local', 'dask'" in kind.output
    assert not (tmp_path / ".lock").exists()  # refused before the store is touched


def _sleep(seconds: float) -> float:
    import time

    time.sleep(seconds)
    return seconds


def test_a_lost_scheduler_is_one_line() -> None:
    with LocalCluster(n_workers=1, processes=True, threads_per_worker=1, dashboard_address=":0",
                      host="127.0.0.1") as doomed:
        cfg = ExecutorConfig(kind="dask", scheduler=doomed.scheduler_address)
        with open_executor(cfg, 1) as pool:
            running = pool.executor.submit(_sleep, 2.0)
            doomed.close()
            with pytest.raises(ExecutorError) as info:
                running.result(timeout=60)
    assert str(info.value) == (f"dask scheduler {cfg.scheduler}: a task was cancelled (the scheduler restarted or "
                               "the connection was lost); rerun to go on")
