"""``python -m workers``: a worker daemon configured from ``FABLOOP_WORKER_*`` and a few flags.

The full command line is ``fabloop worker --help``; this entry point needs only the environment::

    FABLOOP_WORKER_SERVER_URL=http://lab:8000 FABLOOP_WORKER_TOKEN=... python -m workers --concurrency 2
"""

from __future__ import annotations

import argparse
import json
import os
import sys


def main(argv: list[str] | None = None) -> int:
    """Parse flags over the environment, run the daemon, print its summary; returns the exit code."""
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    parser = argparse.ArgumentParser(prog="python -m workers", description=__doc__.splitlines()[0])
    parser.add_argument("--server", dest="server_url")
    parser.add_argument("--token")
    parser.add_argument("--concurrency", type=int)
    parser.add_argument("--evaluator", choices=["sim", "manual", "command"])
    parser.add_argument("--command")
    parser.add_argument("--station")
    parser.add_argument("--operator")
    parser.add_argument("--name")
    parser.add_argument("--campaign", dest="campaign_id", type=int)
    parser.add_argument("--sim-steps", dest="sim_steps", type=int)
    parser.add_argument("--once", action="store_true", default=None)
    parser.add_argument("--log-json", dest="log_json", action="store_true", default=None)
    parser.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    args = vars(parser.parse_args(argv))
    as_json = args.pop("json")
    from pydantic import ValidationError

    from workers.config import WorkerSettings
    from workers.daemon import format_summary, run_daemon

    try:
        settings = WorkerSettings(**{k: v for k, v in args.items() if v is not None})
    except ValidationError as exc:
        sys.stderr.write(f"invalid worker settings:\n{exc}\n")
        return 2
    code, summary = run_daemon(settings)
    sys.stdout.write((json.dumps(summary) if as_json else format_summary(summary)) + "\n")
    return code


if __name__ == "__main__":
    sys.exit(main())
