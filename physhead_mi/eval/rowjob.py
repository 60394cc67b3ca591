"""One row in its own process: ``python -m physhead_mi.eval.rowjob JOB.json RESULT.json``.

Each row runs in a fresh interpreter (its own Dr.Jit state: frozen functions and kernel caches
of one row's fits never meet the next row's), so that a row that crashes — even in native code —
is reported as failed and the others go on. ``JOB.json``: ``{"config", "row", "out", "done",
"variant"}``.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    job = json.loads(Path(argv[0]).read_text())
    from ..variant import set_variant

    set_variant(job["variant"])
    from .config import RowConfig
    from .rows import config_from_job, evaluation_sets, run_row

    cfg = config_from_job(job["config"])
    entry = run_row(RowConfig(**job["row"]), cfg, Path(job["out"]), job["done"], evaluation_sets(cfg))
    from .pipeline import _json_safe

    Path(argv[1]).write_text(json.dumps(_json_safe(entry), indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
