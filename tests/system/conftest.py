"""End-to-end system tests: the installed console script in processes of its own, on a copy of
the checkout. Everything here is marked ``slow``: ``make test`` runs it, ``make test-fast``
does not (the in-process tests beside it cover the same behaviour, faster)."""

from __future__ import annotations

from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        if HERE in Path(str(item.fspath)).resolve().parents:
            item.add_marker(pytest.mark.slow)
