"""The batch's .blend pass: ``python -m noisetail_addon.blender.batch_blend JOBS.json``.

Run by ``core.batch`` (``batch --blend``) in a process of its own after the solves, so that the
Dask workers never import bpy. JOBS.json is a list of ``{"take", "solve" (the result .npz), "path"
(the recording), "frames", "body", "blend", "retarget" ({"target", "preset"} or null: the
user's rig, baked from the solve into the same .blend)}``; each .blend is written under a temporary name and
renamed (a killed pass leaves no half file); one JSON line per job goes to stdout: ``{"take",
"status": "ok" | "failed", "seconds", "error"}``. A job that fails does not stop the others.
"""

from __future__ import annotations

import json
import sys
import time
import traceback
import warnings
from pathlib import Path


def write_job(job: dict) -> dict:
    from ..core.batch.manifest import atomic_path
    from ..core.io import read_take
    from ..core.pipeline import SolveResult
    from .headless import write_blend

    started = time.perf_counter()
    result = SolveResult.load(job["solve"])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the solve reported the reader's warnings already
        take = read_take(job["path"])
    first = int(result.frames[0]) - take.first_frame  # the frames the solve had (a --frames window)
    take = take.subset(slice(first, first + len(result.frames)))
    line = {"take": job["take"], "status": "ok"}
    with atomic_path(Path(job["blend"])) as temporary:
        write_blend(result, temporary, take=take, body=job.get("body"), layout_name=result.layout_name,
                    report=result.report)
        retarget = job.get("retarget")
        if retarget:  # the user's rig joins the take's .blend, baked from the solve just written
            from .retarget import retarget_files

            baked = retarget_files(temporary, retarget["target"], temporary, preset=retarget.get("preset"))
            line.update(rig=baked["rig"], preset=baked["preset"])
            backup = temporary.with_name(temporary.name + "1")  # Blender's .blend1 of the file saved over
            backup.unlink(missing_ok=True)
    line["seconds"] = round(time.perf_counter() - started, 3)
    return line


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        print("usage: python -m noisetail_addon.blender.batch_blend JOBS.json", file=sys.stderr)
        return 2
    jobs = json.loads(Path(argv[0]).read_text())
    failed = 0
    for job in jobs:
        try:
            line = write_job(job)
        except Exception as exc:  # noqa: BLE001 - one take's .blend must not stop the others
            failed += 1
            line = {"take": job.get("take"), "status": "failed", "error": f"{type(exc).__name__}: {exc}",
                    "traceback": traceback.format_exc(limit=4)}
        print(json.dumps(line), flush=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
