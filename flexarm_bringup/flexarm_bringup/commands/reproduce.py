"""``flexarm reproduce``: regenerate docs/figures/*.png and docs/reproduction.json, no ROS."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from ..output import print_json

#: Where the full record lives, and where a partial run writes by default (git ignores out/).
FULL_OUT = "docs"
PARTIAL_OUT = "out/reproduce"


def output_folder(out: str | None, partial: bool) -> Path:
    """``--out``, else :data:`FULL_OUT` (full run) or :data:`PARTIAL_OUT` (partial run)."""
    if out is not None:
        return Path(out)
    return Path(PARTIAL_OUT if partial else FULL_OUT)


def _names(text: str | None) -> list[str] | None:
    if text is None:
        return None
    return [item.strip() for item in text.split(",") if item.strip()]


def register(subparsers) -> None:
    from ..reproduce import SECTIONS, UNIFIED_CASES

    p = subparsers.add_parser(
        "reproduce",
        help="regenerate the paper's figures and every number of docs/reproduction.md",
    )
    p.add_argument(
        "--out",
        default=None,
        help=f"output folder of the JSON record and figures/*.png (default: {FULL_OUT} for the "
        f"full run, which writes reproduction.json; {PARTIAL_OUT} for a partial run (--quick, "
        "--only, --cases), which writes reproduction_partial.json and is ignored by git)",
    )
    p.add_argument(
        "--quick",
        action="store_true",
        help="skip the long sections (coarse control only, nonlinear bisections) and "
        f"scan only the standard and estimator_closed loops at beta = 0; writes "
        f"{PARTIAL_OUT}/reproduction_partial.json and its figures unless --out is given",
    )
    p.add_argument(
        "--only",
        default=None,
        help=f"comma-separated sections ({', '.join(SECTIONS)}); default all",
    )
    p.add_argument(
        "--cases",
        default=None,
        help=f"comma-separated arms ({', '.join(UNIFIED_CASES)}); default all",
    )
    p.add_argument(
        "--critical-from",
        nargs="*",
        default=[],
        metavar="FILE",
        help="`flexarm simulate --find-critical --json` records to use instead of "
        "rerunning those (case, variant) bisections",
    )
    p.add_argument(
        "--markdown",
        action="store_true",
        help="print the tables of docs/reproduction.md from <out>/reproduction.json (runs nothing)",
    )
    p.add_argument("--json", action="store_true", help="print the JSON record")
    p.set_defaults(func=cmd_reproduce)


def cmd_reproduce(args) -> int:
    from ..reproduce import markdown_tables, record_name, reproduce

    if args.markdown:
        with open(output_folder(args.out, False) / "reproduction.json", encoding="utf-8") as handle:
            print(markdown_tables(json.load(handle)))
        return 0
    t0 = time.perf_counter()
    sections, cases = _names(args.only), _names(args.cases)
    name = record_name(args.quick, sections, cases)
    out = output_folder(args.out, name != "reproduction.json")
    print(f"flexarm reproduce: writing {out / name} and {out / 'figures'}/*.png",
          file=sys.stderr, flush=True)
    data = reproduce(
        out,
        quick=args.quick,
        sections=sections,
        cases=cases,
        critical_files=args.critical_from,
    )
    elapsed = time.perf_counter() - t0
    if args.json:
        print_json(data)
    else:
        print(markdown_tables(data))
        print(f"wrote {out / name} and {out / 'figures'} in {elapsed:.0f} s")
    return 0
