"""The wheel (``pip install .``, as for the service) carries what the entry points import."""

from __future__ import annotations

import tomllib

from conftest import REPO


def test_the_wheel_carries_every_entry_point_package() -> None:
    project = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))
    packages = project["tool"]["hatch"]["build"]["targets"]["wheel"]["packages"]
    for script, target in project["project"]["scripts"].items():
        assert target.split(".")[0] in packages, script
