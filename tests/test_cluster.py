"""Cluster jobs (issue 19): the real commands with --cluster on a 2-worker LocalCluster.

Every test runs ``python -m cityweaver`` as a user would (a subprocess: the cluster's worker
processes are its children, and a test can kill them or the client), on the samples and,
where it is present, the corpus. Dask itself is the only thing a test may skip for.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from cityweaver.cluster.engine import Job, plan
from cityweaver.cluster.merge import canonical_text

distributed = pytest.importorskip("distributed")
psutil = pytest.importorskip("psutil")  # a dependency of distributed

ROOT = Path(__file__).resolve().parent.parent
SAMPLES = ROOT / "data" / "samples"
GML = sorted(SAMPLES.glob("*.gml"))
ENV = {**os.environ, "PYTHONUNBUFFERED": "1"}


def cw(*args: object, check: int | None = 0) -> subprocess.CompletedProcess:
    """``cityweaver ARGS`` in a subprocess; asserts its exit code unless ``check`` is None."""
    proc = subprocess.run([sys.executable, "-m", "cityweaver", *map(str, args)],
                          capture_output=True, text=True, env=ENV, cwd=ROOT, timeout=300)
    if check is not None:
        assert proc.returncode == check, proc.stderr[-3000:]
    return proc


def start(*args: object) -> subprocess.Popen:
    """``cityweaver ARGS`` in the background, with Ctrl-C's default meaning (a shell that
    started pytest in the background may have made its children ignore SIGINT)."""
    return subprocess.Popen([sys.executable, "-m", "cityweaver", *map(str, args)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            env=ENV, cwd=ROOT,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))


def wait_for(cond, timeout: float = 120.0, what: str = "") -> None:
    end = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < end, f"timed out waiting for {what}"
        time.sleep(0.05)


def records(out: Path) -> dict[str, dict]:
    return {p.name[:-len(".record.json")]: json.loads(p.read_text())
            for p in out.glob("*.record.json")}


def ids(path: Path) -> list[str]:
    """Every building id of a CityJSON file, as many times as it is there."""
    doc = json.loads(path.read_text())
    return [k for k, o in doc["CityObjects"].items() if o["type"] == "Building"]


def copies(tmp: Path, n: int) -> list[Path]:
    """``n`` copies of the largest sample (80 buildings) under other names: enough units to
    keep two workers busy for a few seconds."""
    big = max(GML, key=lambda p: p.stat().st_size)
    folder = tmp / "copies"
    folder.mkdir()
    out = []
    for i in range(n):
        target = folder / f"5235030{i}_bldg_6697_op.gml"
        shutil.copy(big, target)
        out.append(target)
    return out


def workers(proc: subprocess.Popen) -> list[psutil.Process]:
    """The LocalCluster's worker processes: the client's spawned children."""
    out = []
    for child in psutil.Process(proc.pid).children(recursive=True):
        try:
            cmd = " ".join(child.cmdline())
        except psutil.Error:
            continue
        if "spawn_main" in cmd and "resource_tracker" not in cmd:
            out.append(child)
    return out


@pytest.fixture(scope="module")
def import_job(tmp_path_factory) -> tuple[Path, list[Path]]:
    """One import job with --cluster local:2 over the samples and a few corpus PLATEAU files
    (a zip among them: one unit per member) where the corpus is present."""
    inputs = [*GML, *corpus_files()]
    job = tmp_path_factory.mktemp("import") / "job"
    cw("import", *inputs, "--cluster", "local:2", "-o", job)
    return job, inputs


def corpus_files() -> list[Path]:
    root = ROOT.parent / "shared" / "corpus" / "plateau"
    if not root.is_dir():
        return []
    found = sorted((root / "13111_ota-ku").glob("*.gml"))[:2]
    return found + sorted((root / "20202_matsumoto-shi").glob("*.zip"))[:1]


def sample_shards(job: Path) -> list[Path]:
    """The import job's shards of the three samples."""
    return [job / f"{g.name[:-4]}.city.jsonl" for g in GML]


def test_import_on_two_workers_matches_one_process(tmp_path, import_job):
    """import --cluster local:2, merged, is byte-identical to the single process's output
    (after canonical ordering, and here even before)."""
    job, inputs = import_job
    man = json.loads((job / "manifest.json").read_text())
    assert man["counts"] == {"done": len(man["units"]), "failed": 0, "pending": 0}
    assert len(man["units"]) >= len(inputs)  # a zip is one unit per member
    cw("merge", job, "-o", tmp_path / "merged.city.json")
    cw("import", *inputs, "-o", tmp_path / "single.city.json")
    assert canonical_text(tmp_path / "merged.city.json") == \
        canonical_text(tmp_path / "single.city.json")
    assert (tmp_path / "merged.city.json").read_bytes() == \
        (tmp_path / "single.city.json").read_bytes()
    seq = cw("merge", job, "--seq", "-q").stdout
    assert seq == cw("import", *inputs, "--seq", "-q").stdout


def test_generate_on_two_workers_matches_one_process(tmp_path, import_job):
    """generate --cluster local:2 (the roof model), merged, is byte-identical after canonical
    ordering to one process over the same inputs; each worker loads the model once."""
    job = import_job[0]
    small = [job / f"{g.name[:-4]}.city.jsonl" for g in GML if g.stat().st_size < 10 ** 6]
    shards = [*small]
    for i in range(4 - len(small)):  # four small units (a copy is a unit of its own)
        shards.append(tmp_path / f"copy{i}_{small[0].name}")
        shutil.copy(small[0], shards[-1])
    gen = tmp_path / "generate_job"
    cw("generate", *shards, "--cluster", "local:2", "-o", gen)
    cw("merge", gen, "-o", tmp_path / "gen_merged.city.json")
    cw("generate", *shards, "-o", tmp_path / "gen_single.city.json")
    assert canonical_text(tmp_path / "gen_merged.city.json") == \
        canonical_text(tmp_path / "gen_single.city.json")
    recs = records(gen)
    assert len(recs) == 4 and all(r["status"] == "done" for r in recs.values())
    workers_used = {r["worker"] for r in recs.values()}
    assert sum(r["model_loaded"] for r in recs.values()) == len(workers_used) <= 2


def test_a_killed_worker_loses_only_its_unit_in_flight(tmp_path):
    """SIGKILL of a worker process mid-run: the scheduler reruns its unit elsewhere, the job
    completes, and the merged output has every building exactly once."""
    inputs = copies(tmp_path, 8)
    job = tmp_path / "job"
    proc = start("import", *inputs, "--cluster", "local:2", "-o", job)
    try:
        wait_for(lambda: len(workers(proc)) == 2, what="two workers")
        wait_for(lambda: records(job), what="a first unit")
        busy = {int(r["worker"].rsplit(":", 1)[1]) for r in records(job).values()}
        victim = next((w for w in workers(proc) if w.pid not in busy), workers(proc)[0])
        victim.send_signal(signal.SIGKILL)
        _, err = proc.communicate(timeout=240)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err[-3000:]
    assert not victim.is_running()
    recs = records(job)
    assert len(recs) == 8 and all(r["status"] == "done" for r in recs.values())
    assert victim.pid not in {int(r["worker"].rsplit(":", 1)[1]) for r in recs.values()}
    cw("merge", job, "-o", tmp_path / "merged.city.json")
    cw("import", *inputs, "-o", tmp_path / "single.city.json")
    got, want = ids(tmp_path / "merged.city.json"), ids(tmp_path / "single.city.json")
    assert len(got) == len(want) == 8 * 80 and sorted(got) == sorted(want)
    assert canonical_text(tmp_path / "merged.city.json") == \
        canonical_text(tmp_path / "single.city.json")


def test_an_interrupted_client_resumes_without_redoing_finished_units(tmp_path):
    """Ctrl-C of the client mid-run, then the same command again: finished units are
    skipped (their shards keep their mtime), the rest run, and the merge is complete;
    --force redoes every unit."""
    inputs = copies(tmp_path, 8)
    job = tmp_path / "job"
    args = ("import", *inputs, "--cluster", "local:1", "-o", job)
    proc = start(*args)
    try:
        wait_for(lambda: len(records(job)) >= 2, what="two finished units")
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err[-3000:]
    first = {n: r for n, r in records(job).items() if r["status"] == "done"}
    assert 2 <= len(first) < 8, "the client should have been interrupted mid-run"
    mtimes = {n: (job / r["shard"]).stat().st_mtime_ns for n, r in first.items()}
    man = json.loads((job / "manifest.json").read_text())
    assert man["counts"]["pending"] > 0

    rerun = cw(*args)
    assert f"{len(first)} skipped" in rerun.stderr
    recs = records(job)
    assert len(recs) == 8 and all(r["status"] == "done" for r in recs.values())
    assert {n: (job / first[n]["shard"]).stat().st_mtime_ns for n in first} == mtimes
    cw("merge", job, "-o", tmp_path / "merged.city.json")
    cw("import", *inputs, "-o", tmp_path / "single.city.json")
    assert (tmp_path / "merged.city.json").read_bytes() == \
        (tmp_path / "single.city.json").read_bytes()

    # what a third run would do (the client's plan, no cluster needed): nothing; with other
    # options, or --force, every unit again; a changed input: that unit
    options = {"lod": "highest", "crs": man["options"]["crs"], "crs_override": None}
    paths = [str(p) for p in inputs]
    assert plan(Job("import", paths, job, options))[2] == []
    assert len(plan(Job("import", paths, job, {**options, "lod": "all"}))[2]) == 8
    assert len(plan(Job("import", paths, job, options, force=True))[2]) == 8
    inputs[0].write_bytes(inputs[0].read_bytes() + b"\n")
    assert [t.unit.source for t in plan(Job("import", paths, job, options))[2]] == paths[:1]


def test_bad_input_fails_its_unit_only(tmp_path):
    """A malformed CityGML file fails its unit with a one-line error naming it, in the
    manifest and the summary; the other units (one given as a file:// URL) finish: exit 1.
    When no unit can be done, exit 2."""
    bad = tmp_path / "broken_bldg.gml"
    bad.write_text(GML[0].read_text(encoding="utf-8")[:5000], encoding="utf-8")
    job = tmp_path / "job"
    url = GML[1].resolve().as_uri()
    proc = cw("import", GML[0], bad, url, "--cluster", "local:2", "-o", job, check=1)
    man = json.loads((job / "manifest.json").read_text())
    states = {u["unit"]: u for u in man["units"]}
    assert [u["state"] for u in man["units"]] == ["done", "failed", "done"]
    error = states["broken_bldg"]["error"]
    assert "broken_bldg.gml" in error and "\n" not in error
    assert f"failed broken_bldg: {error}" in proc.stderr
    assert not (job / "broken_bldg.city.jsonl").exists()
    assert not list(job.glob(".*.part"))
    merged = cw("merge", job, "-o", tmp_path / "merged.city.json", check=1)
    assert "broken_bldg" in merged.stderr
    cw("import", GML[0], GML[1], "-o", tmp_path / "single.city.json")
    assert sorted(ids(tmp_path / "merged.city.json")) == \
        sorted(ids(tmp_path / "single.city.json"))

    only_bad = cw("import", bad, "--cluster", "local:1", "-o", tmp_path / "job2", check=2)
    assert "broken_bldg.gml" in only_bad.stderr


def test_validate_on_a_cluster_writes_annotated_shards_and_reports(tmp_path, import_job):
    """validate --cluster: per unit, an annotated shard with the bytes the single-process
    validate writes for that input, and a report; merge counts every building."""
    units = sample_shards(import_job[0])
    job = tmp_path / "val"
    proc = cw("validate", *units, "--cluster", "local:1", "-o", job, check=None)
    assert proc.returncode in (0, 1), proc.stderr[-3000:]
    assert "buildings validated" in proc.stderr
    assert len(list(job.glob("*.report.json"))) == len(units)
    for unit in units:
        single = tmp_path / f"single_{unit.name}"
        cw("validate", unit, "-o", single, "--fail-on", "never")
        assert (job / unit.name).read_bytes() == single.read_bytes()
    merged = cw("merge", job, "-o", tmp_path / "merged.city.json")
    n = sum(len(u.read_text().splitlines()) - 1 for u in units)
    assert f"{n} buildings from {len(units)} units" in merged.stderr
