"""One row in its own process: ``python -m physhead_mi.eval.rowjob JOB.json RESULT.json``.

Each row runs in a fresh interpreter (its own Dr.Jit state: frozen functions and kernel caches
of one row's fits never meet the next row's), so that a row that crashes — even in native code —
is reported as failed and the others go on. ``JOB.json``: ``{"config", "row", "out", "done",
"variant"}``.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import time
from pathlib import Path


def job_config(cfg) -> dict:
    return dataclasses.asdict(cfg)


def config_from_job(d: dict):
    from .config import EvalConfig, RowConfig

    d = dict(d)
    rows = [RowConfig(**r) for r in d.pop("row_list")]
    return EvalConfig(**d, row_list=rows)


def run_in_subprocess(row, cfg, out: Path, done: dict, variant: str) -> dict:
    """Run :func:`physhead_mi.eval.rows.run_row` for ``row`` in a child interpreter."""
    work = Path(out) / "rows" / row.name
    work.mkdir(parents=True, exist_ok=True)
    job, result = work / "job.json", work / "result.json"
    result.unlink(missing_ok=True)
    job.write_text(json.dumps({"config": job_config(cfg), "row": dataclasses.asdict(row),
                               "out": str(out), "done": done, "variant": variant}))
    t0 = time.perf_counter()
    with open(work / "log.txt", "w") as log:
        proc = subprocess.run([sys.executable, "-m", "physhead_mi.eval.rowjob", str(job), str(result)],
                              stdout=log, stderr=subprocess.STDOUT)
    if result.is_file():
        return json.loads(result.read_text())
    tail = (work / "log.txt").read_text()[-600:]
    return {"name": row.name, "label": row.label or row.name, "status": "failed",
            "error": f"the row's process exited with code {proc.returncode} and no result; "
                     f"end of its log: {tail.strip().splitlines()[-1] if tail.strip() else '(empty)'}",
            "cost": {"minutes": (time.perf_counter() - t0) / 60}}


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    job = json.loads(Path(argv[0]).read_text())
    from ..variant import set_variant

    set_variant(job["variant"])
    from .config import RowConfig
    from .rows import evaluation_sets, run_row

    cfg = config_from_job(job["config"])
    entry = run_row(RowConfig(**job["row"]), cfg, Path(job["out"]), job["done"], evaluation_sets(cfg))
    from .pipeline import _json_safe

    Path(argv[1]).write_text(json.dumps(_json_safe(entry), indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
