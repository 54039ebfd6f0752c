"""Drop what the service and the simulation never load from an installed virtual environment.

Run by the image's build stage (``python docker/prune_venv.py VENV``), after the install:

- C++ headers, CMake and pkg-config files, documentation (the cmeel packages ship them);
- example-robot-data's other robots (the iCub's meshes stay) and pybullet_data;
- the test suites inside packages, pip and setuptools;
- copies of one shared library under its versioned names (wheels cannot hold symlinks):
  each copy becomes a symlink to the fully versioned file.

Prints the size before and after.
"""

from __future__ import annotations

import hashlib
import shutil
import sys
from pathlib import Path

KEEP_ROBOTS = {"icub_description"}


def _size(root: Path) -> int:
    return sum(p.lstat().st_size for p in root.rglob("*") if p.is_file() or p.is_symlink())


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()


def _link_library_copies(lib: Path) -> None:
    """libfoo.so, libfoo.so.1 and libfoo.so.1.2.3 with the same bytes: the shorter names become symlinks."""
    groups: dict[tuple[str, str], list[Path]] = {}
    for path in lib.glob("*.so*"):
        if path.is_file() and not path.is_symlink():
            stem = path.name.split(".so")[0]
            digest = hashlib.sha256(path.read_bytes()).hexdigest()
            groups.setdefault((stem, digest), []).append(path)
    for paths in groups.values():
        target = max(paths, key=lambda p: len(p.name))
        for path in paths:
            if path != target:
                path.unlink()
                path.symlink_to(target.name)


def prune(venv: Path) -> None:
    """Prune ``venv`` in place (see the module docstring)."""
    (site,) = venv.glob("lib/python3*/site-packages")
    prefix = site / "cmeel.prefix"
    doomed = [prefix / "include", prefix / "share" / "doc", prefix / "share" / "man", prefix / "lib" / "cmake"]
    doomed += [prefix / "lib" / "pkgconfig", site / "pybullet_data"]
    doomed += list(site.glob("pip")) + list(site.glob("pip-*.dist-info")) + list(site.glob("setuptools*"))
    doomed += [p for p in (prefix / "share").glob("*/cmake")]
    robots = prefix / "share" / "example-robot-data" / "robots"
    doomed += [p for p in robots.iterdir() if p.name not in KEEP_ROBOTS]
    doomed += [p for p in site.glob("*/**/tests") if p.is_dir() and "cds_service" not in p.parts]
    for path in doomed:
        _remove(path)
    for binary in venv.glob("bin/pip*"):
        binary.unlink()
    _link_library_copies(prefix / "lib")


if __name__ == "__main__":
    venv = Path(sys.argv[1])
    before = _size(venv)
    prune(venv)
    print(f"pruned {venv}: {before / 1e6:.0f} MB -> {_size(venv) / 1e6:.0f} MB")
