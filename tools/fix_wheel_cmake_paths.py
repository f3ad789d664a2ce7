#!/usr/bin/env python3
"""Point the ROS 2 wheels' CMake export files at this venv's Python.

The ros-* wheels on PyPI were built in a manylinux container, and their
``share/<pkg>/cmake/*.cmake`` export files (the ``*__rosidl_generator_pyExport.cmake``
ones) still name that container's paths::

    /opt/python/cp311-cp311/include/python3.11
    /opt/python/cp311-cp311/lib/python3.11/site-packages/numpy/_core/include

CMake then refuses to build any interface package that depends on them
("Imported target ... includes non-existent path"). This script rewrites those
paths, in place, to the real Python include directory and the venv's
site-packages, then checks that no ``/opt/python/`` path remains and that every
rewritten directory exists. It exits non-zero, loudly, if either check fails.

Run it with the venv's interpreter (``.venv/bin/python tools/fix_wheel_cmake_paths.py``)
or pass the venv's path as the only argument. Running it again is harmless.
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import sysconfig
from pathlib import Path

# /opt/python/cp311-cp311/include/python3.11 (also cp313t-style free-threaded tags)
INCLUDE_RE = re.compile(r"/opt/python/cp3\d+-cp3\d+t?/include/python3\.\d+t?")
# /opt/python/cp311-cp311/lib/python3.11/site-packages
SITE_RE = re.compile(r"/opt/python/cp3\d+-cp3\d+t?/lib/python3\.\d+t?/site-packages")
LEFTOVER = "/opt/python/"


def venv_paths(venv: Path) -> tuple[Path, Path]:
    """Return (python include dir, site-packages) as seen by the venv's interpreter."""
    if Path(sys.prefix).resolve() == venv.resolve():
        paths = sysconfig.get_paths()
        return Path(paths["include"]), Path(paths["purelib"])
    python = venv / "bin" / "python"
    if not python.exists():
        sys.exit(f"fix_wheel_cmake_paths: no interpreter at {python}")
    out = subprocess.run(
        [
            str(python),
            "-c",
            "import sysconfig; p = sysconfig.get_paths(); print(p['include']); print(p['purelib'])",
        ],
        check=True,
        capture_output=True,
        text=True,
    ).stdout.split("\n")
    return Path(out[0]), Path(out[1])


def cmake_files(venv: Path) -> list[Path]:
    return sorted((venv / "share").glob("*/cmake/*.cmake"))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "venv", nargs="?", default=sys.prefix, help="venv root (default: sys.prefix)"
    )
    args = parser.parse_args(argv)
    venv = Path(args.venv).resolve()
    include_dir, site_packages = venv_paths(venv)

    if not (include_dir / "Python.h").is_file():
        print(f"fix_wheel_cmake_paths: ERROR: no Python.h in {include_dir}", file=sys.stderr)
        return 1
    if not site_packages.is_dir():
        print(f"fix_wheel_cmake_paths: ERROR: no site-packages at {site_packages}", file=sys.stderr)
        return 1

    files = cmake_files(venv)
    if not files:
        print(f"fix_wheel_cmake_paths: ERROR: no share/*/cmake/*.cmake in {venv}", file=sys.stderr)
        return 1

    changed = 0
    for path in files:
        text = path.read_text()
        if LEFTOVER not in text:
            continue
        new = INCLUDE_RE.sub(str(include_dir), text)
        new = SITE_RE.sub(str(site_packages), new)
        if new != text:
            path.write_text(new)
            changed += 1

    # Verification: nothing of the build container may remain, and every include
    # directory that an export file names under the venv or the Python install must exist.
    errors: list[str] = []
    for path in files:
        text = path.read_text()
        for lineno, line in enumerate(text.splitlines(), 1):
            if LEFTOVER in line:
                errors.append(f"{path}:{lineno}: still names {LEFTOVER}: {line.strip()}")
            m = re.search(r'INTERFACE_INCLUDE_DIRECTORIES\s+"([^"]*)"', line)
            if not m:
                continue
            for entry in m.group(1).split(";"):
                if "${" in entry or not entry:
                    continue  # relative to the package prefix, resolved by CMake
                if (
                    entry.startswith((str(site_packages), str(include_dir)))
                    and not Path(entry).is_dir()
                ):
                    errors.append(f"{path}:{lineno}: include dir does not exist: {entry}")
    if errors:
        print("fix_wheel_cmake_paths: ERROR:", file=sys.stderr)
        for e in errors:
            print("  " + e, file=sys.stderr)
        return 1

    print(
        f"fix_wheel_cmake_paths: {changed} file(s) rewritten, {len(files)} checked; "
        f"include={include_dir} site-packages={site_packages}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
