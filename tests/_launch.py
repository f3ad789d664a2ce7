"""Evaluate flexarm.launch.py without `launch`/`launch_ros` (not on PyPI): stand-ins record
the launch arguments and the Node actions the launch file would start."""

from __future__ import annotations

import sys
import types
from contextlib import contextmanager
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
LAUNCH_FILE = REPO_ROOT / "flexarm_bringup" / "launch" / "flexarm.launch.py"


class _LaunchConfiguration:
    def __init__(self, name):
        self.name = name

    def perform(self, context):
        return context[self.name]


@contextmanager
def _standins(created: dict):
    class Node:
        def __init__(self, **kwargs):
            created[kwargs["name"]] = kwargs

    modules = {
        "launch": {"LaunchDescription": lambda entities: entities},
        "launch.actions": {"DeclareLaunchArgument": lambda name, **kw: ("arg", name, kw),
                           "OpaqueFunction": lambda function: ("opaque", function)},
        "launch.substitutions": {"LaunchConfiguration": _LaunchConfiguration},
        "launch_ros": {},
        "launch_ros.actions": {"Node": Node},
    }
    saved = {name: sys.modules.get(name) for name in modules}
    try:
        for name, attrs in modules.items():
            module = types.ModuleType(name)
            module.__dict__.update(attrs)
            sys.modules[name] = module
        yield
    finally:
        for name, module in saved.items():
            if module is None:
                sys.modules.pop(name, None)
            else:
                sys.modules[name] = module


def launch(arguments: dict[str, str] | None = None) -> tuple[dict[str, str], dict[str, dict]]:
    """``(defaults, nodes)``: the declared arguments' defaults, and the keyword arguments of
    each Node action (by node name) for ``arguments`` on top of those defaults."""
    created: dict[str, dict] = {}
    with _standins(created):
        namespace: dict = {"__name__": "flexarm_launch"}
        exec(compile(LAUNCH_FILE.read_text(), str(LAUNCH_FILE), "exec"), namespace)
        entities = namespace["generate_launch_description"]()
        defaults = {e[1]: e[2]["default_value"] for e in entities if e[0] == "arg"}
        opaque = next(e[1] for e in entities if e[0] == "opaque")
        opaque({**defaults, **(arguments or {})})
    return defaults, created
