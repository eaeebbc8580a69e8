"""The product apart from the lab: what the service imports, and what it must never import."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from conftest import REPO

#: Packages the running bridge must never load: the lab's optional dependencies and the lab.
FORBIDDEN = ("torch", "hypothesis", "matplotlib", "onnx", "onnxscript", "dvlbridge_lab", "support")


def _loaded_after(statement: str) -> set[str]:
    """Top-level packages in ``sys.modules`` after ``statement`` ran in a fresh interpreter
    (its own output discarded; a command's SystemExit is its normal end)."""
    code = (
        "import contextlib, io, json, sys\n"
        "with contextlib.redirect_stdout(io.StringIO()), contextlib.suppress(SystemExit):\n"
        f"    {statement}\n"
        "print(json.dumps(sorted(sys.modules)))\n"
    )
    run = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, check=True
    )
    return {name.split(".")[0] for name in json.loads(run.stdout)}


@pytest.mark.parametrize(
    "statement",
    [
        "import dvlbridge.runtime.bridge",
        "from dvlbridge.cli import main; main(['--help'])",
        "from dvlbridge.cli import main; main(['decode', 'data/pd0/vmdas02_os.ENR'])",
    ],
    ids=["daemon", "run-help", "decode"],
)
def test_the_service_loads_no_lab_package(statement: str) -> None:
    loaded = _loaded_after(statement)
    assert "dvlbridge" in loaded
    assert not loaded & set(FORBIDDEN)


def test_the_configuration_loads_no_model_runtime() -> None:
    loaded = _loaded_after("import dvlbridge.config")
    assert "onnxruntime" not in loaded
    assert not loaded & set(FORBIDDEN)
