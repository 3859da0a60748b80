"""``rl-lab-sync [DIR ...]``: send the MLflow writes that a tracking-server outage held back.

An experiment whose server did not answer by its end (``tracking.drain_timeout_s``)
finishes on disk and leaves the unsent writes in ``<output dir>/tracking_pending.json``
(:mod:`rl_lab.outbox`). This command finds every such file under the directories given
(default ``outputs``), sends each file's operations in order to the URI it names (or
``--uri``), and deletes the file once everything is in: the runs then hold every point
exactly once (a point sent twice is ignored by the store) and end with the status the
experiment gave them. Exit status 0 when nothing is left to send.

An experiment killed mid-training has a checkpoint instead; the command lists those,
since running the same ``rl-lab`` command again resumes it and sends its held-back
writes first.
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter
from pathlib import Path
from typing import Optional, Sequence

from rl_lab import checkpoint as ckpt
from rl_lab.config import ConfigError
from rl_lab.outbox import PENDING_NAME, read_pending, send_all, write_pending
from rl_lab.resume import is_running


def find_pending(directories: Sequence[Path]) -> list[Path]:
    return sorted({p for d in directories for p in Path(d).rglob(PENDING_NAME)})


def unfinished_experiments(directories: Sequence[Path]) -> list[Path]:
    """Output dirs holding a checkpoint whose process is gone (a rerun resumes them)."""
    found = {p.parent for d in directories for name in (ckpt.NAME, ckpt.PREVIOUS) for p in Path(d).rglob(name)}
    return sorted(d for d in found if not is_running(d))


def sync_file(path: Path, *, uri: Optional[str], timeout: float) -> tuple[int, int, Counter]:
    """Send one pending file; returns (operations sent, operations left, final statuses sent)."""
    from rl_lab.mlflow_store import RetryingClient, prepare_uri
    from rl_lab.tracking import quick_http_requests

    file_uri, ops = read_pending(path)
    uri = uri or file_uri
    quick_http_requests(uri)
    client = RetryingClient(prepare_uri(uri))  # refuses a dead URI in one line (ConfigError)
    left = send_all(client, ops, uri=uri, timeout=timeout)
    statuses = Counter(op[2] for op in ops[: len(ops) - len(left)] if op[0] == "terminated")
    if left:
        write_pending(path.parent, file_uri, left)  # what was sent is not sent again
    else:
        path.unlink()
    return len(ops) - len(left), len(left), statuses


def parse_args(argv: Optional[Sequence[str]]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="rl-lab-sync", description=__doc__.split("\n\n")[0])
    parser.add_argument("directories", nargs="*", type=Path, default=[Path("outputs")],
                        help="where to look for tracking_pending.json files, recursively (default: outputs)")
    parser.add_argument("--uri", help="send to this tracking URI instead of the one each file names")
    parser.add_argument("--timeout", type=float, default=60.0,
                        help="seconds to keep retrying an unreachable server, per file (default: 60)")
    return parser.parse_args(argv)


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = parse_args(argv)
    missing = [str(d) for d in args.directories if not d.is_dir()]
    if missing:
        print(f"rl-lab-sync: error: no such directory: {', '.join(missing)}", file=sys.stderr)
        return 2
    files = find_pending(args.directories)
    left_total = 0
    for path in files:
        try:
            sent, left, statuses = sync_file(path, uri=args.uri, timeout=args.timeout)
        except (ConfigError, ValueError, OSError) as exc:
            print(f"rl-lab-sync: error: {path}: {exc}", file=sys.stderr)
            left_total += 1
            continue
        ended = ", ".join(f"{n} run(s) {s}" for s, n in sorted(statuses.items()))
        print(f"{path.parent}: sent {sent} operations" + (f"; {ended}" if ended else "")
              + (f"; {left} NOT sent (server unreachable), kept in {path}" if left else ""))
        left_total += left
    for directory in unfinished_experiments(args.directories):
        print(f"{directory}: unfinished (a checkpoint, no process): run the same rl-lab command again to resume "
              f"it; its held-back MLflow writes are sent first")
    if not files:
        print(f"nothing to send: no {PENDING_NAME} under {', '.join(map(str, args.directories))}")
    return 1 if left_total else 0


if __name__ == "__main__":
    sys.exit(main())
