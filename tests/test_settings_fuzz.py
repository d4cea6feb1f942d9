"""Random values for random settings of ``fit --set``: a clean run or one line on stderr with
exit code 2, never a traceback (and nothing left behind by a refusal)."""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
import typing
import warnings
from pathlib import Path

import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from tiny import tiny_args

from neuralsurf.cli import main
from neuralsurf.settings.config import TrainConfig

SCENE = "synthetic:torus?views=6&size=16"


def leaf_names(cls: type, prefix: str = "") -> list[str]:
    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        if dataclasses.is_dataclass(hints[f.name]):
            out += leaf_names(hints[f.name], f"{prefix}{f.name}.")
        else:
            out.append(prefix + f.name)
    return out


KEYS = leaf_names(TrainConfig)
WORDS = ["torch", "cpp", "auto", "tetra4", "analytical", "fourier", "bf16", "cpu", "fixed", ""]
# Small magnitudes, so that an accepted value trains in seconds (a 2^20-entry table with 32
# levels would be a valid, slow run), plus the values that break naive checks.
VALUE = st.one_of(
    st.integers(-2, 12),
    st.sampled_from([0, -1, 10**9, 2**63, 0.5, -0.0, 1e-300, 1e300]),
    st.floats(-20, 20),
    st.sampled_from([math.nan, math.inf, -math.inf]),
    st.booleans(),
    st.none(),
    st.sampled_from(WORDS),
    st.lists(st.integers(-1, 4), max_size=3),
    st.dictionaries(
        st.sampled_from(["coarse", "levels", "lr", "x"]), st.integers(0, 9), max_size=2
    ),
)


def call(argv: list[str]) -> int:
    try:
        return main(argv)
    except SystemExit as exc:
        return int(exc.code or 0)


@settings(max_examples=30, deadline=None, database=None, suppress_health_check=list(HealthCheck))
@given(items=st.lists(st.tuples(st.sampled_from(KEYS), VALUE), min_size=1, max_size=3))
def test_random_settings_run_or_are_refused_in_one_line(tmp_path_factory, capsys, items):
    run = Path(tmp_path_factory.mktemp("fuzz")) / "run"
    sets = tiny_args()
    for key, value in items:
        sets += ["--set", f"{key}={json.dumps(value)}"]
    threads = torch.get_num_threads()
    capsys.readouterr()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            rc = call(["fit", SCENE, "-o", str(run), "--quiet", "--iterations", "3", *sets])
    finally:
        torch.set_num_threads(threads)  # a 'threads' setting is process-wide
    err = capsys.readouterr().err
    assert rc in (0, 2), (items, rc, err)
    if rc == 2:
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("neuralsurf: "), (items, err)
        assert not run.exists() or (run / "checkpoint.pt").exists(), (items, list(run.iterdir()))
    shutil.rmtree(run.parent, ignore_errors=True)
