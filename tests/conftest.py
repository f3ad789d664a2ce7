"""Shared fixtures for the flexarm test suite.

Network rule: every DDS participant that a test starts stays on this machine
(ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST) and gets a ROS_DOMAIN_ID of its own test.

Fixtures
--------
ros_env
    A copy of os.environ for one test: its own ROS_DOMAIN_ID (1..101),
    ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST, ROS_LOG_DIR under tmp_path,
    OPENBLAS_NUM_THREADS=1. Pass it whole to child processes: the ROS 2 wheels
    need the inherited LD_LIBRARY_PATH (see README).
rclpy_context
    An initialised rclpy Context on the ros_env domain, shut down at teardown.
spawn
    spawn(args, **kw) starts ``sys.executable *args`` with ros_env and returns a
    Child; at teardown each child still alive gets SIGINT, then SIGTERM, then SIGKILL.
"""

from __future__ import annotations

import itertools
import os
import signal
import subprocess
import sys
import tempfile
from collections.abc import Iterator, Sequence
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]

# Unit tests also run from a bare checkout (no `make setup`): then import the source trees.
try:
    import flexarm_bringup.cases  # noqa: F401
    import flexarm_observer.stability  # noqa: F401
    import flexarm_plant.integrator  # noqa: F401
except ImportError:
    for _pkg in ("flexarm_bringup", "flexarm_observer", "flexarm_plant"):
        sys.path.insert(0, str(REPO_ROOT / _pkg))
    for _name in [m for m in sys.modules if m.split(".")[0].startswith("flexarm_")]:
        del sys.modules[_name]
INSTALL_DIR = REPO_ROOT / "install"

# Test modules are imported by path (pytest.ini: --import-mode=importlib), so the tree can
# mirror the packages (tests/<package>/test_<module>.py); the shared peers live here.
TESTS_DIR = Path(__file__).resolve().parent
if str(TESTS_DIR) not in sys.path:
    sys.path.insert(0, str(TESTS_DIR))

# Valid domain ids here are 0..101 (above, the ports collide with the ephemeral range or
# overflow); 0 is left to interactive use.
_DOMAIN_MIN, _DOMAIN_COUNT = 1, 101
_domain_counter = itertools.count()
_domain_base = os.getpid() % _DOMAIN_COUNT


def _next_domain_id() -> int:
    return _DOMAIN_MIN + (_domain_base + next(_domain_counter)) % _DOMAIN_COUNT


def pytest_configure(config: pytest.Config) -> None:
    # The test process itself may create nodes: keep it local and its logs out of ~/.ros.
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    if "ROS_LOG_DIR" not in os.environ:
        os.environ["ROS_LOG_DIR"] = tempfile.mkdtemp(prefix="flexarm-ros-log-")


@pytest.fixture
def ros_env(tmp_path: Path) -> dict[str, str]:
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str(_next_domain_id())
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    log_dir = tmp_path / "ros_log"
    log_dir.mkdir(exist_ok=True)
    env["ROS_LOG_DIR"] = str(log_dir)
    env["OPENBLAS_NUM_THREADS"] = "1"
    env["PYTHONUNBUFFERED"] = "1"
    return env


@pytest.fixture
def rclpy_context(ros_env: dict[str, str]) -> Iterator[object]:
    """An rclpy Context on this test's domain (import rclpy lazily: not every test needs it)."""
    import rclpy
    from rclpy.context import Context

    context = Context()
    rclpy.init(context=context, domain_id=int(ros_env["ROS_DOMAIN_ID"]))
    try:
        yield context
    finally:
        if context.ok():
            rclpy.shutdown(context=context)


class Child:
    """A child process whose stdout+stderr go to a log file (no pipe to fill up)."""

    def __init__(self, proc: subprocess.Popen, log_path: Path, args: Sequence[str]):
        self.proc = proc
        self.log_path = log_path
        self.args = list(args)

    @property
    def pid(self) -> int:
        return self.proc.pid

    def poll(self) -> int | None:
        return self.proc.poll()

    def output(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")
        except FileNotFoundError:
            return ""

    def wait(self, timeout: float) -> int:
        return self.proc.wait(timeout=timeout)

    def stop(self, grace: float = 5.0) -> int | None:
        """SIGINT, then SIGTERM, then SIGKILL, to the child's process group."""
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
            if self.proc.poll() is not None:
                break
            try:
                os.killpg(self.proc.pid, sig)
            except ProcessLookupError:
                break
            try:
                self.proc.wait(timeout=grace)
            except subprocess.TimeoutExpired:
                continue
        return self.proc.poll()


@pytest.fixture
def spawn(ros_env: dict[str, str], tmp_path: Path):
    """Start Python child processes; all are stopped at teardown."""
    children: list[Child] = []

    def _spawn(
        args: Sequence[str],
        env: dict[str, str] | None = None,
        python: bool = True,
        cwd: str | os.PathLike[str] | None = None,
        name: str | None = None,
    ) -> Child:
        argv = [sys.executable, *args] if python else list(args)
        log_path = tmp_path / f"{name or 'child'}-{len(children)}.log"
        with open(log_path, "wb") as log:
            proc = subprocess.Popen(
                argv,
                env=dict(env if env is not None else ros_env),
                stdin=subprocess.DEVNULL,
                stdout=log,
                stderr=subprocess.STDOUT,
                cwd=cwd,
                start_new_session=True,  # its own process group, so stop() reaches grandchildren
            )
        child = Child(proc, log_path, argv)
        children.append(child)
        return child

    yield _spawn

    for child in reversed(children):
        child.stop()
