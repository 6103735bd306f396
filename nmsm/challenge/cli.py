"""``nmsm challenge``: the Grand Challenge's commands.

- ``nmsm challenge template``: print a commented submission file;
- ``nmsm challenge check SUB.toml``: read a submission with the strict schema, print its
  parsed intervention (JSON) or every reason it is rejected (exit status 1);
- ``nmsm challenge evaluate SUB.toml [--predictor MODULE:FUNCTION] [--results OUT]
  [--time-limit S]``: predict the baseline and the submission in this process, print the
  score card (JSON; also OUT/<stem>/score_card.json, default OUT = results next to SUB);
- ``nmsm challenge score DIR [--predictor MODULE:FUNCTION] [--results OUT]
  [--scheduler ADDRESS|serial] [--workers N] [--time-limit S]``: score every submission
  in DIR on dask.distributed (a LocalCluster of N workers by default) and write the score
  cards and the leaderboard into OUT (default DIR/results).

The predictor is the official one (:data:`nmsm.challenge.predictor.DEFAULT_PREDICTOR`)
unless ``--predictor`` names another (an organizer's test stand-in).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ..errors import NmsmError

USAGE = ("usage: nmsm challenge template | check SUB.toml | evaluate SUB.toml [--predictor "
         "MODULE:FUNCTION] [--results OUT] [--time-limit S] | score DIR [--predictor "
         "MODULE:FUNCTION] [--results OUT] [--scheduler ADDRESS|serial] [--workers N] "
         "[--time-limit S]")


def _options(command, rest):
    parser = argparse.ArgumentParser(prog=f"nmsm challenge {command}")
    parser.add_argument("path")
    from .predictor import DEFAULT_PREDICTOR

    parser.add_argument("--predictor", default=DEFAULT_PREDICTOR)
    parser.add_argument("--results", default=None)
    parser.add_argument("--time-limit", type=float, default=None)
    if command == "score":
        parser.add_argument("--scheduler", default=None)
        parser.add_argument("--workers", type=int, default=2)
    try:
        args = parser.parse_args(rest)
    except SystemExit as exc:
        if exc.code == 0:
            raise
        raise NmsmError(USAGE) from None
    if command == "score" and args.workers < 1:
        raise NmsmError(f"nmsm challenge score: --workers must be at least 1 "
                        f"(got {args.workers})")
    return args


def cli_main(argv) -> int:
    """Run ``nmsm challenge ARGS``; returns the exit status."""
    argv = list(argv)
    try:
        if not argv:
            raise NmsmError(USAGE)
        if argv[0] in ("-h", "--help"):
            print(USAGE)
            print(__doc__)
            return 0
        command, rest = argv[0], argv[1:]
        if command == "template" and not rest:
            from .submission import TEMPLATE

            print(TEMPLATE, end="")
        elif command == "check" and len(rest) == 1:
            from .submission import read_submission

            sub = read_submission(rest[0])
            print(json.dumps(sub.as_dict(), indent=2))
        elif command == "evaluate":
            from .evaluate import evaluate_submission

            args = _options(command, rest)
            path = Path(args.path)
            out = Path(args.results) if args.results else path.parent / "results"
            card = evaluate_submission(path, out, args.predictor, time_limit=args.time_limit)
            print(json.dumps(card.as_dict(), indent=2))
        elif command == "score":
            from .evaluate import score_submissions

            args = _options(command, rest)
            folder = Path(args.path)
            if not folder.is_dir():
                raise NmsmError(f"{folder}: no such folder of submissions")
            out = Path(args.results) if args.results else folder / "results"
            score_submissions(folder, out, args.predictor, scheduler=args.scheduler,
                                      n_workers=args.workers, time_limit=args.time_limit)
            print((out / "leaderboard.md").read_text(), end="")
            print(f"score cards and leaderboard in {out}")
        else:
            raise NmsmError(USAGE)
    except NmsmError as exc:
        print(f"nmsm challenge: error: {exc}", file=sys.stderr)
        return 1
    return 0
