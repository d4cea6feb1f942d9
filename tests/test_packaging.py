"""What `pip install .` puts in the package: every file the code reads at run time."""

import fnmatch
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "src" / "neuralsurf"


def test_every_non_python_file_of_the_package_is_package_data():
    """Setuptools installs only .py files unless package-data names the others: without it
    a regular install has no C++ source, and every run falls back to the slow reference."""
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())
    patterns = config["tool"]["setuptools"]["package-data"]["neuralsurf"]
    files = [
        p.relative_to(PACKAGE).as_posix()
        for p in PACKAGE.rglob("*")
        if p.is_file() and p.suffix not in (".py", ".pyc") and "__pycache__" not in p.parts
    ]
    assert "csrc/hashgrid_cpu.cpp" in files
    missing = [f for f in files if not any(fnmatch.fnmatch(f, pat) for pat in patterns)]
    assert not missing, f"not installed by `pip install .`: {missing}"
