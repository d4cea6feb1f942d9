"""Shared fixtures: the real test data in ../shared/data and tiny synthetic captures on disk
(written by :mod:`builders`)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from builders import Rig, write_neus_capture, write_transforms_capture

SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """``../shared/data`` beside the repository; missing data is a failure, never a skip."""
    expected = ("spot", "dtu_scan24", "fox")
    missing = [name for name in expected if not (SHARED_DATA / name).is_dir()]
    if missing:
        pytest.fail(
            f"test data missing: {', '.join(missing)} not found in {SHARED_DATA} "
            "(the real captures must be in ../shared/data relative to the repository root)"
        )
    return SHARED_DATA


@pytest.fixture
def write_transforms(tmp_path: Path) -> Callable[..., Path]:
    """:func:`builders.write_transforms_capture` into ``tmp_path / name``; returns the folder."""

    def write(rig: Rig, name: str = "capture", **kwargs) -> Path:
        return write_transforms_capture(tmp_path / name, rig, **kwargs)

    return write


@pytest.fixture
def write_neus(tmp_path: Path) -> Callable[..., Path]:
    """:func:`builders.write_neus_capture` into ``tmp_path / name``; returns the folder."""

    def write(rig: Rig, scale_mat: np.ndarray, name: str = "neus", **kwargs) -> Path:
        return write_neus_capture(tmp_path / name, rig, scale_mat, **kwargs)

    return write


def pytest_terminal_summary(terminalreporter) -> None:
    """The bad-input catalogue's cases per command (test_catalogue.py), passed and failed."""
    counts: dict[str, list[int]] = {}
    for outcome, column in (("passed", 0), ("failed", 1)):
        for report in terminalreporter.stats.get(outcome, []):
            nodeid = getattr(report, "nodeid", "")
            if "test_catalogue.py::test_bad_input[" not in nodeid or report.when != "call":
                continue
            command = nodeid.split("[", 1)[1].split(":", 1)[0]
            counts.setdefault(command, [0, 0])[column] += 1
    if counts:
        parts = [
            f"{c} {p}" + (f" ({f} failed)" if f else "") for c, (p, f) in sorted(counts.items())
        ]
        terminalreporter.write_line("bad-input catalogue, cases per command: " + ", ".join(parts))
