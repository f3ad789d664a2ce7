"""``flexarm replay BAG``: the offline twin of a recorded run (:mod:`..replay`)."""

from __future__ import annotations

import yaml

from ..output import print_json, print_mapping


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "replay", help="rerun a recorded DDS run offline with its command timing; compare",
        description="Rerun the offline loop with the application instant of every command (the "
                    "bag's actuation topic, else measurement stamp + the plant's "
                    "actuation_delay) and the samples the run lost; print the run's and the "
                    "twin's summaries and the largest difference of their tip angles.")
    p.add_argument("bag", help="bag directory (or its .mcap/.db3 file)")
    p.add_argument("--case", default=None, help="case name, if the bag does not say")
    p.add_argument("--actuation-delay", type=float, default=None, metavar="S",
                   help="bags without the actuation topic: the plant's actuation delay (s)")
    p.add_argument("--ignore-actuation", action="store_true",
                   help="use the fallback even when the bag has the actuation topic")
    p.add_argument("--initial", choices=("deflected", "undeformed"), default=None)
    p.add_argument("--param", "-p", action="append", default=[], metavar="observer.NAME=VALUE",
                   help="observer parameter of the twin (on top of the bag's)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_replay)


def cmd_replay(args) -> int:
    from ..bag_analysis import BagError
    from ..replay import replay

    overrides = {}
    for item in args.param:
        key, sep, value = item.partition("=")
        node, dot, name = key.partition(".")
        if not sep or node != "observer" or not dot or not name:
            raise ValueError(f"--param must be observer.NAME=VALUE, got {item!r}")
        overrides[name] = yaml.safe_load(value)
    try:
        result = replay(args.bag, case=args.case, actuation_delay=args.actuation_delay,
                        observer_overrides=overrides, initial=args.initial,
                        use_actuation=not args.ignore_actuation)
    except BagError as error:
        raise ValueError(str(error)) from None
    if args.json:
        print_json(result)
        return 0
    print_mapping(result["run"], title="run (from the bag)")
    print_mapping(result["twin"], title="twin (offline, replayed timing)")
    print_mapping(result["replayed"], title="replayed")
    print(f"max tip angle difference: {result['max_tip_angle_difference_deg']} deg; "
          f"same verdict: {result['same_verdict']}")
    return 0
