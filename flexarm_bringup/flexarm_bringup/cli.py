"""``flexarm``: the project's command-line tool.

Each sub-command lives in its own module under :mod:`flexarm_bringup.commands`
and registers itself through ``register(subparsers)``. Every command takes
``--json`` for machines and prints a readable table otherwise.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from flexarm_plant.dds_profile import default_dds_environment

COMMAND_MODULES = (
    "flexarm_bringup.commands.physics",  # cases, equilibrium, modes, bench
    "flexarm_bringup.commands.simulate",  # simulate, stability
    "flexarm_bringup.commands.run",  # run (the DDS node graph)
    "flexarm_bringup.commands.param",  # param get / set
    "flexarm_bringup.commands.analyze",  # analyze BAG
    "flexarm_bringup.commands.reproduce",  # reproduce (docs/reproduction.md)
    "flexarm_bringup.commands.sweep",  # sweep (critical dt over a dt range)
    "flexarm_bringup.commands.jitter",  # jitter-map (P(converged) over dt and jitter)
    "flexarm_bringup.commands.replay",  # replay BAG (the offline twin of a run)
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="flexarm",
        description="Flexible robot arm (Lee, Haynes, Wang, Tsai): physics, control, ROS 2 graph.",
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    subparsers.required = True
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as error:
            if error.name == name:  # command not part of this build
                continue
            raise
        module.register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    # LOCALHOST when unset, then the loopback profile; the runner's children inherit both
    default_dds_environment()
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # e.g. piped into `head`
        sys.stderr.close()
        return 141
    except (ValueError, FileNotFoundError) as error:
        print(f"flexarm {args.command}: error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
