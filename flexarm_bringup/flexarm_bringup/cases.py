"""The paper's cases: the parameter YAML files in ``flexarm_bringup/config``.

Those ROS 2 parameter files are the single source of every case: the nodes
read them through ``--params-file``, and the CLI and the tests through
:func:`node_parameters`, which merges sections the way rcl does for one node
(``/**`` first, then ``/**/<node>``, then ``<node>``), and :func:`load_case` (the plant case
and the controller parameters the offline loop takes). Looking a case up by name happens here
only. Pure Python, no ROS.
"""

from __future__ import annotations

import os
import re
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING, Any

import yaml

if TYPE_CHECKING:
    from flexarm_observer.config import ControllerParameters
    from flexarm_plant.case import ArmCase

PACKAGE = "flexarm_bringup"
_CASE_NAME = re.compile(r"^[A-Za-z0-9_\-]+$")


def config_dir() -> Path:
    """The case-file folder: ``$FLEXARM_CONFIG_DIR``, the source tree, or the installed share."""
    env = os.environ.get("FLEXARM_CONFIG_DIR")
    if env:
        return Path(env)
    here = Path(__file__).resolve().parent
    source = here.parent / "config"
    if source.is_dir():
        return source
    try:
        from ament_index_python.packages import get_package_share_directory

        return Path(get_package_share_directory(PACKAGE)) / "config"
    except Exception:  # noqa: BLE001 - fall through to a clear error below
        pass
    # installed layout: <prefix>/lib/python3.X/site-packages/flexarm_bringup
    for parent in here.parents:
        candidate = parent / "share" / PACKAGE / "config"
        if candidate.is_dir():
            return candidate
    raise FileNotFoundError(
        "cannot find the flexarm_bringup config directory; set FLEXARM_CONFIG_DIR"
    )


def case_names() -> list[str]:
    """Names of the shipped cases, in figure order (``fig6`` .. ``fig12``)."""

    def key(name: str):
        digits = re.findall(r"\d+", name)
        return (int(digits[0]) if digits else 10**6, name)

    return sorted((p.stem for p in config_dir().glob("*.yaml")), key=key)


def case_path(name: str) -> Path:
    """Path of a case file given its name (``fig8``) or a path to a YAML file."""
    candidate = Path(name)
    if candidate.suffix in (".yaml", ".yml") and candidate.is_file():
        return candidate
    if not _CASE_NAME.match(name):
        raise ValueError(f"invalid case name {name!r}")
    path = config_dir() / f"{name}.yaml"
    if not path.is_file():
        raise ValueError(f"unknown case {name!r}; known cases: {', '.join(case_names())}")
    return path


@lru_cache(maxsize=64)
def _load(path: str) -> dict[str, dict[str, Any]]:
    with open(path, encoding="utf-8") as handle:
        data = yaml.safe_load(handle)
    if not isinstance(data, dict):
        raise ValueError(f"{path}: not a ROS 2 parameter file")
    sections: dict[str, dict[str, Any]] = {}
    for key, body in data.items():
        if not isinstance(body, dict) or not isinstance(body.get("ros__parameters"), dict):
            raise ValueError(f"{path}: section {key!r} has no 'ros__parameters' mapping")
        sections[str(key)] = dict(body["ros__parameters"])
    return sections


def node_parameters(name: str, node: str) -> dict[str, Any]:
    """The parameters node ``node`` (``plant`` or ``observer``) gets from case ``name``."""
    sections = _load(str(case_path(name)))
    merged: dict[str, Any] = {}
    for key in ("/**", f"/**/{node}", f"/{node}", node):
        merged.update(sections.get(key, {}))
    return merged


def load_case(name: str, damping: float | None = None) -> tuple[ArmCase, ControllerParameters]:
    """The plant case and the controller parameters of case ``name`` (or a YAML path).

    ``damping``: the plant's damping ratio beta (eq 92) instead of the case file's.
    """
    from flexarm_observer.config import controller_parameters_from
    from flexarm_plant.case import arm_case_from_parameters

    plant = node_parameters(name, "plant")
    if damping is not None:
        plant = {**plant, "damping_ratio": float(damping)}
    arm_case = arm_case_from_parameters(plant)
    return arm_case, controller_parameters_from(node_parameters(name, "observer"))
