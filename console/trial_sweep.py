"""Running Table I's trial families: in this process, a process pool, or Ray; resumable.

A *job* is one trial seed's family of one method (``core.sim.bench.run_family``: the method's
correction variants fork from one run) on one scenario. Jobs are independent and seeded, so
where they run does not change their events: the local pool and Ray give identical results.

Every finished job is appended to a JSONL file (a header line naming the sweep, then one
line per job) as it finishes, so a killed sweep keeps what it has; ``resume=True`` reads the
file back, checks it belongs to the same sweep, and runs only the jobs it lacks.

Ray (``pip install -e '.[cluster]'``): ``address=None`` starts a local Ray for the run
(``num_cpus=workers``); an address (``ray://host:10001`` or ``auto``) joins a cluster whose
nodes have this package installed. Each Ray worker process loads perception once.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

from console.errors import UserError


@dataclass(frozen=True)
class Job:
    """One seed's family of one method on one scenario (plain data: it crosses processes)."""

    names: tuple[str, ...]
    seed: int
    scenario: dict
    grasp_tol_m: float | None = None  # --grasp-tol-mm (None: each method's own)

    @property
    def key(self) -> str:
        return f"{','.join(self.names)}@{self.seed}"


@dataclass(frozen=True)
class JobResult:
    """A finished job: each configuration's events (dicts), and its cost: wall and CPU seconds
    of the process that ran it (CPU time is what a shared machine does not inflate) against
    the simulated seconds (the family's longest trial)."""

    key: str
    seed: int
    events: dict[str, list[dict]]
    wall_s: float
    sim_s: float
    cpu_s: float | None = None  # None: a partial file written before CPU time was kept

    def to_line(self) -> str:
        return json.dumps({"key": self.key, "seed": self.seed, "events": self.events,
                           "wall_s": self.wall_s, "sim_s": self.sim_s, "cpu_s": self.cpu_s}) + "\n"

    @staticmethod
    def from_line(d: dict) -> "JobResult":
        cpu = d.get("cpu_s")
        return JobResult(str(d["key"]), int(d["seed"]), d["events"], float(d["wall_s"]), float(d["sim_s"]),
                         None if cpu is None else float(cpu))


# --- the worker side (a pool process or a Ray worker: perception loaded once) -----------------

_WORKER: dict = {}


def init_worker(weights: str | None) -> None:
    """Load the segmenter and the arms' calibration once per process, one thread each, and
    import what a trial runs (perception pulls in scipy and filterpy: seconds), so a job's
    time is the trial's own, not the process's start-up."""
    if _WORKER.get("weights", object()) == weights:
        return
    import cv2

    import core.perception  # noqa: F401
    import core.sim.trial  # noqa: F401
    from console.weights import load_needle_segmenter, shipped_corrections

    cv2.setNumThreads(1)
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:  # pragma: no cover - torch is a dependency
        pass
    _WORKER.clear()
    _WORKER.update(weights=weights, segmenter=load_needle_segmenter(None if weights is None else Path(weights)),
                   corrections=shipped_corrections())


def run_job(job: Job) -> JobResult:
    """Run one job in this process (``init_worker`` first)."""
    from console.options import with_grasp_tol
    from core.perception import PipelinePerception
    from core.scenario import scenario_from_dict
    from core.sim.bench import run_family, trial_config
    from core.sim.trial import SimTrial

    t0, c0 = time.perf_counter(), time.process_time()
    scenario = scenario_from_dict(job.scenario)
    seg = _WORKER["segmenter"]

    def perception(rig, radius_m):  # the rig and radius perception believes in (errors on)
        return PipelinePerception.default(rig, scenario.camera.distance_m, seg, radius_m)

    def make(cfg):
        return SimTrial(scenario, cfg, job.seed, perception, corrections=_WORKER["corrections"])

    cfgs = [dataclasses.replace(c, controller=with_grasp_tol(c.controller, job.grasp_tol_m))
            for c in map(trial_config, job.names)]
    fam = run_family(cfgs, make)
    # Simulated seconds: the family's longest trial (forks share the part before their fork).
    sim_s = max((evs[-1].t_s - evs[0].t_s for evs in fam.values() if evs), default=0.0)
    return JobResult(job.key, job.seed, {n: [e.to_dict() for e in evs] for n, evs in fam.items()},
                     time.perf_counter() - t0, sim_s, time.process_time() - c0)


def _pool_job(args: tuple[Job, str | None]) -> JobResult:
    job, weights = args
    init_worker(weights)
    return run_job(job)


# --- where jobs run ---------------------------------------------------------------------------


def _local(jobs: list[Job], weights: str | None, workers: int) -> Iterator[JobResult]:
    if workers == 1:
        for job in jobs:
            yield _pool_job((job, weights))
        return
    import multiprocessing as mp

    with mp.get_context("spawn").Pool(workers) as pool:
        yield from pool.imap_unordered(_pool_job, [(j, weights) for j in jobs])


def _ray(jobs: list[Job], weights: str | None, workers: int, address: str | None) -> Iterator[JobResult]:
    try:
        import ray
    except ImportError as exc:
        raise UserError("--ray needs Ray: pip install -e '.[cluster]'") from exc
    root = str(Path(__file__).resolve().parents[1])
    env = {"env_vars": {"PYTHONPATH": os.pathsep.join([root, os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep),
                        "OMP_NUM_THREADS": "1"}}
    started = not ray.is_initialized()
    if started:
        if address is None:
            ray.init(num_cpus=workers, runtime_env=env, include_dashboard=False, log_to_driver=False)
        else:
            ray.init(address=address, runtime_env=env, log_to_driver=False)
    try:
        task = ray.remote(num_cpus=1)(_pool_job)
        pending = [task.remote((j, weights)) for j in jobs]
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for ref in done:
                yield ray.get(ref)
    finally:
        if started:
            ray.shutdown()


# --- the sweep --------------------------------------------------------------------------------


def _read_partial(path: Path, header: dict) -> dict[str, JobResult]:
    lines = [ln for ln in path.read_text().splitlines() if ln.strip()]
    if not lines:
        return {}
    try:
        first = json.loads(lines[0])
    except json.JSONDecodeError as exc:
        raise UserError(f"{path}: not a partial results file ({exc})") from exc
    if first.get("_header") != header:
        raise UserError(f"{path}: it belongs to another sweep (configs, seeds or scenarios differ); "
                        "run without --resume to start over")
    out: dict[str, JobResult] = {}
    for k, ln in enumerate(lines[1:], start=2):
        try:
            r = JobResult.from_line(json.loads(ln))
        except (json.JSONDecodeError, KeyError, TypeError, ValueError):
            if k == len(lines):  # a line cut short by the kill: that job runs again
                break
            raise UserError(f"{path}:{k}: unreadable result line") from None
        out[r.key] = r
    return out


def run_sweep(jobs: list[Job], *, weights: str | None, workers: int, partial: Path, header: dict,
              resume: bool = False, ray_address: str | None | bool = False,
              on_result: Callable[[JobResult], None] = lambda r: None) -> dict[str, JobResult]:
    """Run ``jobs`` (skipping those ``partial`` already holds when ``resume``), appending each
    result to ``partial`` as it finishes; returns every job's result by key.

    ``ray_address``: False = the local pool; None = a local Ray; a string = that Ray cluster."""
    have = _read_partial(partial, header) if resume and partial.exists() else {}
    for r in have.values():
        on_result(r)
    todo = [j for j in jobs if j.key not in have]
    partial.parent.mkdir(parents=True, exist_ok=True)
    mode = "a" if have else "w"
    if mode == "a":  # drop a cut-short last line before appending
        text = partial.read_text()
        keep = [ln for ln in text.splitlines() if ln.strip()][: 1 + len(have)]
        partial.write_text("\n".join(keep) + "\n")
    with partial.open(mode) as f:
        if mode == "w":
            f.write(json.dumps({"_header": header}) + "\n")
            f.flush()
        runs: Iterable[JobResult] = (_local(todo, weights, workers) if ray_address is False
                                     else _ray(todo, weights, workers, ray_address or None))
        for r in runs:
            f.write(r.to_line())
            f.flush()
            os.fsync(f.fileno())
            have[r.key] = r
            on_result(r)
    return have


def sweep_header(**fields: Any) -> dict:
    """What identifies a sweep (plain JSON), for the partial file's first line."""
    return json.loads(json.dumps(fields))
