"""A copy of the checkout as a fresh clone has it, for tests that run the tool on the repository
itself (tests/system/test_readme_examples.py, the committed safety case in tests/test_report.py)."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent

_SKIP = frozenset({".venv", ".git", "__pycache__", ".pytest_cache", ".mypy_cache", ".ruff_cache", ".hypothesis"})


def tracked_files() -> list[str]:
    """What a commit of the working tree would hold: the files git tracks and the untracked
    ones it does not ignore (no build outputs, no campaign shards)."""
    try:
        out = subprocess.run(["git", "-C", str(REPO), "ls-files", "--cached", "--others", "--exclude-standard", "-z"],
                             capture_output=True, check=True).stdout.decode()
        return sorted({p for p in out.split("\0") if p})
    except (OSError, subprocess.CalledProcessError):  # not a git checkout: everything but caches and shards
        out_files = []
        for p in REPO.rglob("*"):
            rel = p.relative_to(REPO)
            if p.is_file() and not _SKIP & set(rel.parts) and not (rel.parts[0] == "campaigns" and len(rel.parts) > 3):
                out_files.append(rel.as_posix())
        return sorted(out_files)


def fresh_copy(into: Path) -> Path:
    """Copy those files into ``into`` (a fresh clone's content, without its .git)."""
    for rel in tracked_files():
        src = REPO / rel
        if src.is_file():
            dst = into / rel
            dst.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dst)
    return into
