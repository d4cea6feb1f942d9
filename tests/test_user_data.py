"""Cases that lost or mixed a user's data: process deleting the photos, resume from another
folder training on another capture, two fits into one run folder, leftovers of killed runs.

(NeuS captures with a view removed are in ``test_scene.py``.)
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from builders import make_rig, write_rgb, write_transforms_capture
from tiny import tiny_args, tiny_config

from neuralsurf.cli import main
from neuralsurf.data.spec import DataSpec
from neuralsurf.lock import folder_lock
from neuralsurf.process.pipeline import MARKER, clean_leftovers
from neuralsurf.train.trainer import Trainer

TINY = tiny_args()


def call(argv: list[str]) -> int:
    try:
        return main(argv)
    except SystemExit as exc:
        return int(exc.code or 0)


def photos(folder: Path, n: int = 4) -> None:
    for i in range(n):
        write_rgb(folder / f"{i}.png", 40, 30, seed=i)


def tree(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in root.rglob("*") if p.is_file()}


# -- process never touches its input ----------------------------------------------------------


@pytest.mark.parametrize(
    "output, relation",
    [("photos", "is the input"), (".", "contains the input"), ("photos/out", "lies inside")],
)
def test_process_output_is_never_the_input_or_around_it(tmp_path, capsys, output, relation):
    photos(tmp_path / "photos")
    (tmp_path / "notes.txt").write_text("mine")
    before = tree(tmp_path)
    rc = call(["process", str(tmp_path / "photos"), "-o", str(tmp_path / output), "--overwrite"])
    err = capsys.readouterr().err
    assert rc == 2 and relation in err and err.count("\n") == 1, err
    assert tree(tmp_path) == before


def test_process_masks_folder_is_input_too(tmp_path, capsys):
    photos(tmp_path / "photos")
    photos(tmp_path / "masks")
    before = tree(tmp_path)
    argv = ["process", str(tmp_path / "photos"), "--masks", str(tmp_path / "masks")]
    rc = call([*argv, "-o", str(tmp_path / "masks"), "--overwrite"])
    assert rc == 2 and "--masks" in capsys.readouterr().err
    assert tree(tmp_path) == before


def test_process_overwrite_replaces_only_its_own_capture(tmp_path, capsys):
    photos(tmp_path / "photos")
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "thesis.tex").write_text("years of work")
    rc = call(["process", str(tmp_path / "photos"), "-o", str(mine), "--overwrite"])
    err = capsys.readouterr().err
    assert rc == 2 and MARKER in err and "not one" in err, err
    assert (mine / "thesis.tex").read_text() == "years of work"
    # A capture process wrote passes the check (and then fails on 4 tiny random photos).
    (mine / MARKER).write_text("")
    rc = call(["process", str(tmp_path / "photos"), "-o", str(mine), "--overwrite", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and MARKER not in err, err
    assert (mine / "thesis.tex").exists(), "a failed run must leave the old capture in place"


def test_process_removes_what_a_killed_run_left(tmp_path):
    out = tmp_path / "data"
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (tmp_path / f".data.partial-{dead.pid}-abcd1234" / "images").mkdir(parents=True)
    alive = tmp_path / f".data.partial-{os.getpid()}-0000ffff"  # a run still going: kept
    alive.mkdir()
    # Killed between moving the old capture aside and moving the new one in: put it back.
    (tmp_path / ".data.old-x1" / "data").mkdir(parents=True)
    (tmp_path / ".data.old-x1" / "data" / "transforms.json").write_text("{}")
    clean_leftovers(out)
    assert sorted(p.name for p in tmp_path.iterdir()) == [alive.name, "data"]
    assert (out / "transforms.json").read_text() == "{}"


# -- runs remember their capture --------------------------------------------------------------


def capture(root: Path, seed: int) -> Path:
    rig = make_rig(n=4)
    intr = {"fl_x": 30.0, "fl_y": 30.0, "cx": 12.0, "cy": 9.0, "w": rig.width, "h": rig.height}
    return write_transforms_capture(root, rig, intrinsics=intr, seed=seed)


def test_resume_from_another_folder_trains_on_the_same_capture(tmp_path, monkeypatch, capsys):
    a, b = tmp_path / "a", tmp_path / "b"
    capture(a / "cap", seed=0)
    capture(b / "cap", seed=50)  # another capture at the same relative path
    run = tmp_path / "run"
    monkeypatch.chdir(a)
    assert (
        call(["fit", "cap", "-o", str(run), "--quiet", "--iterations", "2", "--no-mesh", *TINY])
        == 0
    )
    stored = json.loads((run / "data.json").read_text())
    assert stored["path"] == str(a / "cap") and stored["fingerprint"]
    monkeypatch.chdir(b)
    argv = ["fit", "--resume", "-o", str(run), "--quiet", "--no-mesh", "--iterations"]
    assert call([*argv, "4"]) == 0
    assert json.loads((run / "data.json").read_text())["path"] == str(a / "cap")
    # The capture changed under the run: refused, nothing trained.
    capture(a / "cap", seed=0)
    pose = json.loads((a / "cap" / "transforms.json").read_text())
    pose["frames"][1]["transform_matrix"][0][3] += 0.5
    (a / "cap" / "transforms.json").write_text(json.dumps(pose))
    capsys.readouterr()
    assert call([*argv, "6"]) == 2
    err = capsys.readouterr().err
    assert "not the one" in err and str(a / "cap") in err, err


@pytest.mark.parametrize(
    "extra, fragment",
    [
        (["--preset", "ng"], "--preset"),
        (["--downscale", "2"], "--downscale"),
        (["--format", "transforms"], "--format"),
        (["--radius", "2"], "--radius"),
        (["--center", "0", "0", "0"], "--center"),
        (["--holdout-every", "4"], "--holdout-every"),
        (["OTHER"], "leave DATA out"),
    ],
)
def test_resume_refuses_what_it_would_ignore(tmp_path, capsys, extra, fragment):
    cap = capture(tmp_path / "cap", seed=0)
    run = tmp_path / "run"
    first = ["fit", str(cap), "-o", str(run), "--quiet", "--iterations", "2", "--no-mesh"]
    assert call([*first, *TINY]) == 0
    other = str(capture(tmp_path / "other", seed=9))
    extra = [other if a == "OTHER" else a for a in extra]
    capsys.readouterr()
    rc = call(["fit", "--resume", "-o", str(run), "--quiet", *extra])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and fragment in err, err


# -- one process per run folder ---------------------------------------------------------------


def test_a_second_fit_into_a_busy_run_folder_is_refused(tmp_path, capsys):
    cap = capture(tmp_path / "cap", seed=0)
    run = tmp_path / "run"
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, time; from pathlib import Path; from neuralsurf.lock import folder_lock\n"
            "with folder_lock(Path(sys.argv[1]), 'fit'):\n"
            "    print('held', flush=True); time.sleep(60)",
            str(run),
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "held"
        rc = call(["fit", str(cap), "-o", str(run), "--quiet", "--iterations", "2", *TINY])
        err = capsys.readouterr().err
        assert rc == 2 and f"pid {holder.pid}" in err and "in use" in err, err
        assert sorted(p.name for p in run.iterdir()) == [".lock"]
    finally:
        holder.kill()
        holder.wait()
    # The holder was killed: the kernel released its lock, so the next fit runs.
    rc = call(["fit", str(cap), "-o", str(run), "--quiet", "--iterations", "2", "--no-mesh", *TINY])
    assert rc == 0
    assert not (run / ".lock").exists()


def test_two_fits_at_once_one_trains_the_other_is_refused(tmp_path):
    cap = capture(tmp_path / "cap", seed=0)
    run = tmp_path / "run"
    argv = [
        sys.executable,
        "-m",
        "neuralsurf",
        "fit",
        str(cap),
        "-o",
        str(run),
        "--quiet",
        "--iterations",
        "40",
        "--no-mesh",
        *TINY,
    ]
    procs = [subprocess.Popen(argv, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    results = [(p.wait(timeout=300), p.stderr.read()) for p in procs]
    codes = sorted(rc for rc, _ in results)
    assert codes == [0, 2], results
    refused = next(err for rc, err in results if rc == 2)
    assert "in use by" in refused or "already holds a run" in refused, refused
    rows = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
    steps = [r["step"] for r in rows if "loss" in r]
    assert steps == sorted(set(steps)), "two runs wrote one log"


def test_a_run_that_never_trained_does_not_block_a_rerun(tmp_path, capsys):
    cap = capture(tmp_path / "cap", seed=0)
    run = tmp_path / "run"
    # What a fit killed in its first step leaves: the start-of-run checkpoint, at step 0.
    trainer = Trainer(tiny_config(2), DataSpec(str(cap)), run)
    run.mkdir()
    trainer.save()
    rc = call(["fit", str(cap), "-o", str(run), "--quiet", "--iterations", "2", "--no-mesh", *TINY])
    assert rc == 0, capsys.readouterr().err
    # A run that trained is kept.
    rc = call(["fit", str(cap), "-o", str(run), "--quiet", "--iterations", "2", "--no-mesh", *TINY])
    assert rc == 2 and "already holds a run" in capsys.readouterr().err


def test_lock_file_names_the_holder_and_is_removed(tmp_path):
    folder = tmp_path / "new"
    with folder_lock(folder, "mesh"):
        assert (folder / ".lock").read_text().split() == [str(os.getpid()), "mesh"]
    assert not folder.exists()  # it made the folder and nothing else was written there


def test_a_write_removes_the_temporaries_a_killed_write_left(tmp_path):
    from neuralsurf.atomic import atomic_write_text

    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = tmp_path / f".mesh.ply.{dead.pid}-k3x9.tmp.ply"  # kill -9 during a mesh write
    running = tmp_path / f".mesh.ply.{os.getppid()}-a1b2.tmp.ply"  # a writer still going
    other = tmp_path / f".report.md.{dead.pid}-zz.tmp.md"  # another file's: its own next write
    for p in (stale, running, other):
        p.write_text("partial")
    atomic_write_text(tmp_path / "mesh.ply", "complete")
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        [running.name, other.name, "mesh.ply"]
    )
