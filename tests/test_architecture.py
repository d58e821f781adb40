"""The layers of docs/architecture.md hold, and the contracts that say so can fail; no two
public classes of the package share a name.

``make lint`` runs ``lint-imports`` on the checkout; here the same contracts run on a copy
of the package into which one forbidden import was written, and must refuse it.
"""

from __future__ import annotations

import ast
import shutil
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import pytest

from tests.conftest import REPO

LINT = Path(sys.executable).with_name("lint-imports")


def _lint(root: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(LINT), "--config", str(root / "pyproject.toml"), "--no-cache"],
                          cwd=root, capture_output=True, text=True, timeout=120, check=False,
                          env={"PYTHONPATH": str(root), "PATH": "/usr/bin:/bin"})


@pytest.fixture(scope="module")
def checkout(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("arch")
    shutil.copytree(REPO / "cageverify", root / "cageverify", ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(REPO / "pyproject.toml", root / "pyproject.toml")
    return root


def test_the_package_keeps_its_contracts(checkout: Path) -> None:
    got = _lint(checkout)
    assert got.returncode == 0, got.stdout[-3000:] + got.stderr[-2000:]
    assert "2 kept, 0 broken" in got.stdout


@pytest.mark.parametrize(("module", "line", "says"), [
    ("spec.py", "import cageverify.cli", "layers"),  # a lower layer importing the CLI
    ("report/builder.py", "from cageverify.cli import common", "layers"),  # the report below its CLI
    ("sim/rollout.py", "from cageverify.analysis import envelope", "layers"),
    ("ops.py", "import cageverify.spec", "layers"),  # two independent modules of one layer
    ("analysis/rss.py", "import cageverify.analysis.repair", "circle"),  # repair imports rss
])
def test_a_forbidden_import_breaks_a_contract(checkout: Path, tmp_path: Path, module: str, line: str,
                                              says: str) -> None:
    root = tmp_path / "copy"
    shutil.copytree(checkout, root)
    path = root / "cageverify" / module
    path.write_text(path.read_text() + f"\n{line}  # noqa\n")
    got = _lint(root)
    assert got.returncode != 0, got.stdout[-3000:]
    broken = [ln for ln in got.stdout.splitlines() if " BROKEN" in ln]
    assert broken and any(says in ln for ln in broken), got.stdout[-3000:]


def test_no_public_class_name_is_defined_twice() -> None:
    """One name, one meaning: evidence's Verdict, Kind and State are the only ones of their
    names (the prover's is ProofVerdict, the vehicle's VehicleState, ...)."""
    where: dict[str, list[str]] = defaultdict(list)
    for path in sorted((REPO / "cageverify").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.ClassDef) and not node.name.startswith("_"):
                where[node.name].append(f"{path.relative_to(REPO)}:{node.lineno}")
    assert not {name: at for name, at in where.items() if len(at) > 1}
