"""The batch: plan the session's takes, run them one take per Dask task, keep the manifest, write
the morning report.

Order of work: each subject's calibration take goes first (with priority); when it ends, the
subject's calibration (layout + betas) is saved in ``OUT/calibrations/`` and the subject's other
takes are solved with it. A subject with a calibration saved by an earlier run starts with its
takes at once. A rerun skips every take done with the same bytes and options; when nothing is left
to do, no cluster is started at all.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from .manifest import (STATUS_DONE, STATUS_FAILED, STATUS_RETRY, Manifest, options_hash, remove_partials,
                       write_json_atomic)
from .session import SessionTake, Subject, discover, file_checksum, safe_name
from .worker import PROGRESS_TOPIC, output_paths, solve_take_task

BATCH_FORMAT = "noisetail-batch-1"  # part of every options hash: a new format redoes the takes
CALIBRATION_FORMAT = "noisetail-subject-calibration-1"
BEST_CANDIDATES = 3  # --calibrate-on best: calibrate on this many of a subject's takes, keep the best
# When this many of a subject's takes in a row could not calibrate it (a blind solve of a subject
# the model knows badly labels few frames confidently), its other takes are not held back one
# by one any longer: each is solved at once, calibrated on itself.
CALIBRATION_TRIES = 2
CALIBRATION_PRIORITY = 10  # Dask priority of calibration takes: a subject's other takes wait for them
ROLE_CALIBRATION, ROLE_CALIBRATED, ROLE_PLAIN = "calibration", "calibrated", "plain"
ROLE_OWN = "own"  # calibrated on itself, after the subject's calibration failed (CALIBRATION_TRIES)


@dataclass
class BatchConfig:
    takes: list[str]
    out: Path
    scheduler: str | None = None  # tcp://HOST:8786; None: a LocalCluster
    workers: int | None = None  # LocalCluster worker processes (default: one per core)
    cluster: str | None = None  # slurm | pbs (dask-jobqueue)
    cluster_config: str | None = None
    jobs: int = 1
    retries: int = 2
    blend: bool = False
    retarget: str | None = None  # a rig file (.blend, .fbx, .bvh): every take's .blend also gets it, animated
    retarget_preset: str | None = None  # the rig's joint -> bone preset (default: found from its bones)
    layout: str | None = None
    model: str | None = None
    body: str | None = None
    frames: str | None = None
    labeled: bool = False
    subject: str | None = None
    calibrate: bool = True
    calibrate_on: str = "first"  # first | best
    recalibrate: bool = False
    solve_options: dict = field(default_factory=dict)
    preview: bool = True
    quiet: bool = False
    on_event: object = None  # called with each worker event dict (tests and benchmarks: kill a worker mid-take)


class CalibrationStore:
    """``OUT/calibrations/SUBJECT.json`` (layout + betas + where it came from) and
    ``SUBJECT_layout.json`` (the layout alone, for ``solve --layout``)."""

    def __init__(self, out: Path):
        self.folder = Path(out) / "calibrations"

    def path(self, subject: str) -> Path:
        return self.folder / f"{safe_name(subject)}.json"

    def load(self, subject: str) -> dict | None:
        path = self.path(subject)
        if not path.is_file():
            return None
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}: not a readable subject calibration ({exc}); delete it to calibrate again") from exc
        if data.get("format") != CALIBRATION_FORMAT or "layout" not in data or "betas" not in data:
            raise ValueError(f"{path}: field 'format'/'layout'/'betas' missing: not a NoiseTail subject calibration")
        data["loaded_from"] = str(path)
        return data

    def save(self, subject: str, take: SessionTake, calibrated: dict, options: str) -> dict:
        identity = options_hash({"layout": calibrated["layout"], "betas": calibrated["betas"]})
        data = {"format": CALIBRATION_FORMAT, "subject": subject, "id": identity, "options_hash": options,
                "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                "source": {"take": take.take_id, "path": str(take.path), "checksum": take.checksum,
                           "frames": take.frames},
                "summary": calibrated.get("summary", {}), "betas": calibrated["betas"], "layout": calibrated["layout"]}
        write_json_atomic(self.folder / f"{safe_name(subject)}_layout.json", calibrated["layout"])
        write_json_atomic(self.path(subject), data)
        data["layout_file"] = str(self.folder / f"{safe_name(subject)}_layout.json")
        return data


@dataclass
class _SubjectState:
    subject: Subject
    calibration: dict | None = None
    waiting: list = field(default_factory=list)  # takes waiting for the calibration
    candidates: dict = field(default_factory=dict)  # take id -> row (None while running), calibrating takes
    tried: set = field(default_factory=set)


class Batch:
    def __init__(self, config: BatchConfig):
        from ..pipeline import SolveOptions

        self.started_at = time.perf_counter()  # a rerun's cost includes finding and hashing the takes
        self.config = config
        self.out = Path(config.out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.manifest = Manifest(self.out)
        self.store = CalibrationStore(self.out)
        self.subjects, self.notes = discover(config.takes, out=self.out, subject=config.subject, frames=config.frames)
        self.notes += self.manifest.notes
        self.model = None if config.labeled else str(_model_path(config.model))
        self.calibrating = config.calibrate and not config.labeled and config.solve_options.get("calibrate", True)
        solve_options = asdict(SolveOptions.from_any(config.solve_options))
        solve_options.pop("interruptible")
        self.base_options = {"format": BATCH_FORMAT, "model": None if self.model is None else {
            "name": Path(self.model).name, "sha256": file_checksum(Path(self.model))}, "body": config.body,
            "layout": config.layout, "solve": solve_options, "preview": config.preview}
        self.states = {s.name: _SubjectState(s) for s in self.subjects}
        self.takes = {t.take_id: t for s in self.subjects for t in s.takes}
        self.roles: dict[str, tuple] = {}  # take id -> (role, calibration) of its current task
        self.attempts: dict[str, int] = {}
        self.started: dict[str, int] = {}  # take id -> the attempt a worker said it started
        self.submissions = 0
        self.counts = {"solved": 0, "failed": 0, "skipped": 0, "failed_before": 0, "retried": 0}
        self.pending = []  # (take, role, calibration) to submit
        self.client = None
        self.futures = None
        self.bar = None
        self.dashboard = None

    # ------------------------------------------------------------------ planning
    def spec(self, take: SessionTake, role: str, calibration: dict | None) -> dict:
        layout = self.states[take.subject].subject.layout or self.config.layout
        hashed = {**self.base_options, "layout": layout, "frames": take.frames, "role": role,
                  "calibration": calibration["id"] if role == ROLE_CALIBRATED else None}
        return {"take": take.take_id, "subject": take.subject, "path": str(take.path), "frames": take.frames,
                "checksum": take.checksum, "options_hash": options_hash(hashed), "model": self.model,
                "body": self.config.body, "layout": layout, "calibrate": role in (ROLE_CALIBRATION, ROLE_OWN),
                "calibration": {"layout": calibration["layout"], "betas": calibration["betas"]}
                if role == ROLE_CALIBRATED else None,
                "solve_options": dict(self.config.solve_options), "out": str(self.out.resolve()),
                "preview": self.config.preview}

    def calibration_options(self, subject: Subject) -> str:
        """What a subject's calibration depends on besides its take: a saved one made with other
        options is made again."""
        return options_hash({**self.base_options, "layout": subject.layout or self.config.layout})

    def _queue(self, take: SessionTake, role: str, calibration: dict | None) -> bool:
        """Queue the take's task unless the manifest says it is settled; True when queued."""
        spec = self.spec(take, role, calibration)
        settled = self.manifest.settled(take.take_id, take.checksum, spec["options_hash"], self.out)
        if (role == ROLE_CALIBRATION and settled == STATUS_DONE and calibration is None
                and self.manifest.rows[take.take_id].get("calibrated_here")):
            settled = None  # it calibrated the subject, but the calibration file is gone: calibrate again
        if settled == STATUS_DONE:
            self.counts["skipped"] += 1
            return False
        if settled == STATUS_FAILED:
            self.counts["failed_before"] += 1
            self.notes.append(f"{take.take_id}: failed before on these same bytes ({self.manifest.rows[take.take_id]['error']}); "
                              "not tried again until the file changes")
            return False
        self.roles[take.take_id] = (role, calibration)
        self.pending.append(spec)
        return True

    def plan(self) -> None:
        for state in self.states.values():
            subject = state.subject
            if not self.calibrating:
                for take in subject.takes:
                    self._queue(take, ROLE_PLAIN, None)
                continue
            calibration = None if self.config.recalibrate else self.store.load(subject.name)
            if calibration is not None:
                source = self.takes.get(calibration["source"]["take"])
                if source is not None and source.checksum != calibration["source"]["checksum"]:
                    self.notes.append(f"subject {subject.name}: its calibration take {source.take_id} changed "
                                      "since it was calibrated: calibrating again")
                    calibration = None
                elif calibration.get("options_hash") != self.calibration_options(subject):
                    self.notes.append(f"subject {subject.name}: its saved calibration was made with other solve "
                                      "options (model, body, layout or stages): calibrating again")
                    calibration = None
            state.calibration = calibration
            if calibration is not None:
                for take in subject.takes:
                    role = ROLE_CALIBRATION if take.take_id == calibration["source"]["take"] else ROLE_CALIBRATED
                    self._queue(take, role, calibration)
                continue
            count = BEST_CANDIDATES if self.config.calibrate_on == "best" else 1
            for take in subject.calibration_order():
                if len(state.candidates) >= count:
                    state.waiting.append(take)
                elif len(state.tried) >= CALIBRATION_TRIES:  # an earlier run found no calibration
                    self._queue(take, ROLE_OWN, None)
                elif self._queue(take, ROLE_CALIBRATION, None):
                    state.candidates[take.take_id] = None
                    state.tried.add(take.take_id)
                elif self.manifest.rows.get(take.take_id, {}).get("role") == ROLE_CALIBRATION:
                    state.tried.add(take.take_id)  # done before without calibrating the subject, or failed

    # ------------------------------------------------------------------ running
    def run(self) -> dict:
        started = self.started_at
        self.manifest.append({"kind": "run", "event": "start", "takes": len(self.takes),
                              "subjects": len(self.subjects), "options": self.base_options})
        self.plan()
        if self.pending:
            self._run_on_dask()
        if self.config.blend or self.config.retarget:
            self._blend_pass()
        left = remove_partials(self.out / "takes")
        if left:
            self.notes.append(f"removed {len(left)} partial output(s) that killed workers left")
        wall = time.perf_counter() - started
        self.manifest.append({"kind": "run", "event": "end", "wall_s": wall, **self.counts})
        from .report import write_reports

        rows = [self.manifest.rows[t] for t in sorted(self.takes) if t in self.manifest.rows]
        report_paths = write_reports(self.out, rows, self.subjects, self.store, self.notes,
                                     {"wall_s": wall, **self.counts, "dashboard": self.dashboard})
        return {"wall_s": wall, **self.counts, "takes": len(self.takes), "subjects": len(self.subjects),
                "rows": rows, "reports": report_paths, "notes": self.notes, "dashboard": self.dashboard}

    def _say(self, text: str) -> None:
        if self.config.quiet:
            return
        if self.bar:
            self.bar.write(text, file=sys.stderr)
        else:
            print(text, file=sys.stderr, flush=True)

    def _on_event(self, event) -> None:
        _, message = event
        if message.get("event") == "started":
            self.started[message["take"]] = message["attempt"]
        if callable(self.config.on_event):
            self.config.on_event(message)
        if message.get("event") == "started":
            self._say(f"  start  {message['take']} on {message['host']} pid {message['pid']}"
                      f" (attempt {message['attempt']})")
        elif message.get("event") == "progress":
            self._say(f"  ...    {message['take']}: {message['done']}/{message['total']} frames "
                      f"({100 * message['done'] / message['total']:.0f} %)")

    def _connect(self):
        from distributed import Client

        from .cluster import jobqueue_cluster, local_cluster

        if self.config.scheduler:
            return Client(self.config.scheduler), None
        if self.config.cluster:
            cluster = jobqueue_cluster(self.config.cluster, self.config.cluster_config, self.config.jobs)
        else:
            cluster = local_cluster(self.config.workers)
        return Client(cluster), cluster

    def _submit(self, spec: dict) -> None:
        attempt = self.attempts.get(spec["take"], 0) + 1
        self.attempts[spec["take"]] = attempt
        spec = {**spec, "attempt": attempt}
        role = self.roles[spec["take"]][0]
        self.submissions += 1  # a key per submission: a requeued take must not meet its failed key again
        key = f"solve-{spec['take']}-{attempt}-{spec['options_hash']}-{self.submissions}"
        future = self.client.submit(solve_take_task, spec, key=key, pure=False,
                                    priority=CALIBRATION_PRIORITY if role == ROLE_CALIBRATION else 0)
        future.spec = spec
        self.futures.add(future)

    def _run_on_dask(self) -> None:
        from distributed import as_completed

        self.client, cluster = self._connect()
        try:
            self.dashboard = self.client.dashboard_link
            self._say(f"Dask: {len(self.client.scheduler_info(n_workers=-1)['workers'])} worker(s) at "
                      f"{self.client.scheduler.address}; dashboard {self.dashboard}")
            self.client.subscribe_topic(PROGRESS_TOPIC, self._on_event)
            try:
                from tqdm import tqdm

                self.bar = None if self.config.quiet else tqdm(total=len(self.pending), unit="take", desc="batch",
                                                               file=sys.stderr)
            except ImportError:  # the bar is a nicety; the per-take lines say the same
                self.bar = None
            self.futures = as_completed()
            for spec in self.pending:
                self._submit(spec)
            for future in self.futures:
                self._finished(future)
        finally:
            if self.bar:
                self.bar.close()
            self.client.close()
            if cluster is not None:
                cluster.close()

    def _finished(self, future) -> None:
        spec = future.spec
        take = self.takes[spec["take"]]
        try:
            row = future.result()
        except Exception as exc:  # noqa: BLE001 - a killed worker, a full disk: retried, then reported
            error = f"{type(exc).__name__}: {exc}"
            if type(exc).__name__ == "KilledWorker" and self.started.get(take.take_id) != spec["attempt"]:
                # Queued on the worker that died, never started: it cost nothing, it is no attempt.
                self.attempts[take.take_id] -= 1
                self._say(f"  requeue {take.take_id} (its worker died before it started)")
                self._submit({k: v for k, v in spec.items() if k != "attempt"})
                return
            if spec["attempt"] <= self.config.retries:
                self.counts["retried"] += 1
                self._record(take, spec, {"status": STATUS_RETRY, "error": error, "error_type": type(exc).__name__})
                self._say(f"  retry  {take.take_id} (attempt {spec['attempt']} failed: {error})")
                self._submit({k: v for k, v in spec.items() if k != "attempt"})
                return
            row = {"status": STATUS_FAILED, "error": error, "error_type": type(exc).__name__}
        calibrated = row.get("calibrated")  # the layout and betas: to calibrations/, not the manifest
        row = self._record(take, spec, row)
        self.counts["solved" if row["status"] == STATUS_DONE else "failed"] += 1
        if self.bar:
            self.bar.update(1)
        self._say(_line(row))
        role = self.roles[take.take_id][0]
        if role == ROLE_CALIBRATION:
            self._calibration_ended(take, calibrated)

    def _record(self, take: SessionTake, spec: dict, row: dict) -> dict:
        role, calibration = self.roles[take.take_id]
        row = {k: v for k, v in row.items() if k != "calibrated"} | {"calibrated_here": bool(row.get("calibrated"))}
        row.update(kind="take", take=take.take_id, subject=take.subject, subject_source=take.subject_source,
                   path=str(take.path), frames=take.frames, checksum=take.checksum,
                   options_hash=spec["options_hash"], attempt=spec["attempt"], role=role,
                   calibration=_calibration_note(role, calibration, row))
        self.manifest.append(row)
        return row

    def _calibration_ended(self, take: SessionTake, calibrated: dict | None) -> None:
        state = self.states[take.subject]
        if state.calibration is not None:
            return  # a rerun's calibration take, solved with the saved calibration's identity
        state.candidates[take.take_id] = {"calibrated": calibrated}
        if any(value is None for value in state.candidates.values()):
            return  # --calibrate-on best: wait for every candidate
        made = [(value["calibrated"]["summary"].get("rmse_after_mm", float("inf")), take_id, value["calibrated"])
                for take_id, value in state.candidates.items() if value["calibrated"] is not None]
        if not made:
            state.candidates = {}
            while state.waiting and len(state.tried) < CALIBRATION_TRIES:
                follower = state.waiting.pop(0)
                state.tried.add(follower.take_id)
                if self._submit_or_skip(follower, ROLE_CALIBRATION, None):
                    self._say(f"  note   subject {take.subject}: no calibration from {', '.join(sorted(state.tried))}; "
                              f"trying {follower.take_id}")
                    state.candidates[follower.take_id] = None
                    return
            if state.waiting:
                self._say(f"  note   subject {take.subject}: no calibration from {', '.join(sorted(state.tried))}; "
                          f"its {len(state.waiting)} other take(s) are each calibrated on itself")
            for follower in state.waiting:
                self._submit_or_skip(follower, ROLE_OWN, None)
            state.waiting = []
            return
        _, best_id, calibrated = min(made)
        state.calibration = self.store.save(take.subject, self.takes[best_id], calibrated,
                                            self.calibration_options(state.subject))
        self._say(f"  calib  subject {take.subject}: calibrated on {best_id} "
                  f"({calibrated['summary'].get('rmse_before_mm', float('nan')):.1f} -> "
                  f"{calibrated['summary'].get('rmse_after_mm', float('nan')):.1f} mm); "
                  f"{len(state.waiting)} take(s) follow with it")
        others = [self.takes[t] for t in state.candidates if t != best_id]  # --calibrate-on best's others
        for follower in others + state.waiting:
            self._submit_or_skip(follower, ROLE_CALIBRATED, state.calibration)
        state.waiting = []

    def _submit_or_skip(self, take: SessionTake, role: str, calibration: dict | None) -> bool:
        if not self._queue(take, role, calibration):
            return False
        if self.bar:
            self.bar.total += 1
            self.bar.refresh()
        self._submit(self.pending[-1])
        return True

    # ------------------------------------------------------------------ the .blend pass
    def _blend_pass(self) -> None:
        """One Blender-module process writes the .blend of every solved take that lacks one."""
        import subprocess

        jobs = []
        for take_id in sorted(self.takes):
            row = self.manifest.rows.get(take_id)
            if not row or row.get("status") != STATUS_DONE:
                continue
            blend = output_paths(take_id)["solve"][:-len(".npz")] + ".blend"
            retarget = self._retarget_job()
            outputs = row.get("outputs", {})
            if (self.out / blend).is_file() and outputs.get("blend") == blend and row.get("retarget_job") == retarget:
                continue
            jobs.append({"take": take_id, "solve": str(self.out / row["outputs"]["solve"]), "path": row["path"],
                         "frames": row.get("frames"), "body": self.config.body, "blend": str(self.out / blend),
                         "relative": blend, "retarget": retarget})
        if not jobs:
            return
        jobs_path = self.out / "blend_jobs.json"
        write_json_atomic(jobs_path, jobs)
        self._say(f"writing {len(jobs)} .blend file(s) in a Blender-module process")
        process = subprocess.run([sys.executable, "-m", "noisetail_addon.blender.batch_blend", str(jobs_path)],
                                 capture_output=True, text=True)
        by_take = {job["take"]: job for job in jobs}
        for line in process.stdout.splitlines():
            try:
                result = json.loads(line)
            except json.JSONDecodeError:
                continue
            job = by_take.get(result.get("take"))
            if job is None:
                continue
            row = dict(self.manifest.rows[job["take"]])
            if result.get("status") == "ok":
                row["outputs"] = {**row.get("outputs", {}), "blend": job["relative"]}
                row["retarget_job"] = job["retarget"]  # the rig the .blend holds (None: none)
                if result.get("rig"):
                    row["retarget"] = {"rig": result["rig"], "preset": result.get("preset")}
                row["timings"] = {**row.get("timings", {}), "blend_s": result.get("seconds")}
                row.pop("blend_error", None)
            else:
                row["blend_error"] = result.get("error")
            self.manifest.append(row)
            self._say(f"  blend  {job['take']}: {result.get('status')} {result.get('error') or ''}".rstrip())
        if process.returncode != 0:
            tail = (process.stderr or "").strip().splitlines()[-3:]
            self.notes.append("the .blend pass failed: " + " | ".join(tail)
                              + " (the .blend needs the 'blender' extra: pip install -e \".[blender]\")")
        jobs_path.unlink(missing_ok=True)

    def _retarget_job(self) -> dict | None:
        """What the .blend pass bakes onto the user's rig (None: no rig asked for)."""
        if not self.config.retarget:
            return None
        return {"target": str(Path(self.config.retarget).resolve()), "preset": self.config.retarget_preset}


def _model_path(model: str | None) -> Path:
    from ..infer import default_model_path

    path = Path(model) if model else default_model_path()
    if not path.is_file():
        raise ValueError(f"{path}: landmark model not found")
    return path.resolve()


def _calibration_note(role: str, calibration: dict | None, row: dict) -> dict:
    """How the take was calibrated, for the manifest and the report."""
    why = row.get("summary", {}).get("calibration_skipped") or "no calibration came of it"
    if role == ROLE_PLAIN:
        return {"how": "none (the layout as given)"}
    if role == ROLE_OWN:
        if row.get("calibrated_here"):
            return {"how": "calibrated on itself (the subject's calibration takes could not calibrate it)"}
        if row.get("status") == STATUS_DONE:
            return {"how": f"tried to calibrate on itself: {why}; the layout as given", "failed": True}
        return {"how": "to be calibrated on itself (failed)"}
    if role == ROLE_CALIBRATED:
        loaded = " (saved by an earlier run)" if calibration.get("loaded_from") else ""
        return {"how": f"with the subject's calibration from {calibration['source']['take']}{loaded}",
                "source": calibration["source"]["take"], "id": calibration["id"]}
    if row.get("calibrated_here"):
        return {"how": "calibrated on this take (the subject's calibration take)"}
    if row.get("status") == STATUS_DONE:
        return {"how": f"tried to calibrate the subject on this take: {why}; the layout as given", "failed": True}
    return {"how": "the subject's calibration take (failed)"}


def _line(row: dict) -> str:
    if row["status"] != STATUS_DONE:
        return f"FAILED {row['take']}: {row.get('error')}"
    s = row.get("summary", {})
    median = s.get("residual_median_mm")
    return (f"ok     {row['take']}: {s.get('frames_solved')}/{s.get('frames_total')} frames, residual median "
            f"{median if median is None else round(median, 1)} mm, {row['timings']['wall_s']:.1f} s "
            f"(pid {row['worker']['pid']}); calibration: {row['calibration']['how']}")


def run_batch(config: BatchConfig) -> dict:
    """Run the batch ``config`` describes (see the module text); returns its summary."""
    return Batch(config).run()
