"""Running out of resources: an output folder that cannot be written, a disk that fills up
while a file is written, a GPU that runs out of memory. Each is one clear line (exit code 2)
and leaves no partial or temporary file behind; out-of-memory shrinks the chunk and goes on.

The disk is filled by patching the atomic writer's file so that it takes a few bytes and then
raises ``ENOSPC`` (a partial temporary file really is on disk and must be removed). An
unwritable folder is ``chmod 0o500``, or, when the tests run as root (who writes anyway), a
patched ``tempfile.mkstemp`` that refuses that folder with ``EACCES``.
"""

from __future__ import annotations

import errno
import io
import os
import stat
import tempfile
from pathlib import Path

import numpy as np
import pytest
import torch
from builders import SAMPLING, TINY_SCENE, call, snapshot, sphere_model, state, train_tiny
from tiny import tiny_args

import neuralsurf.atomic
from neuralsurf.atomic import atomic_write, atomic_write_bytes, check_writable
from neuralsurf.chunks import Chunks
from neuralsurf.errors import NeuralsurfError
from neuralsurf.mesh import extract_mesh
from neuralsurf.render.image import render_view

DISK_FULL = "disk full (no space left on device)"


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    return train_tiny(tmp_path_factory.mktemp("trained"))


class FullDisk:
    """A file whose disk fills after ``room`` bytes: the write that crosses it writes what fits,
    then raises ENOSPC, as a real full disk does."""

    def __init__(self, file: io.BufferedWriter, room: int):
        self.file, self.room = file, room

    def write(self, data) -> int:
        data = bytes(data)
        fits = data[: max(self.room, 0)]
        self.file.write(fits)
        self.file.flush()
        self.room -= len(fits)
        if len(fits) < len(data):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return len(data)

    def fileno(self) -> int:
        # Writers that find a descriptor (Pillow) write to it directly, past this object.
        raise io.UnsupportedOperation("fileno")

    def __getattr__(self, name):
        return getattr(self.file, name)

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.file.close()


@pytest.fixture
def full_disk(monkeypatch):
    """Fill the disk for atomic writes of files named ``name`` (all files with None)."""
    partial = []

    def fill(name: str | None = None, room: int = 64) -> list[Path]:
        def fake_open(path, mode="r", *args, **kwargs):
            f = open(path, mode, *args, **kwargs)
            if name is None or Path(path).name.startswith(f".{name}."):
                partial.append(Path(path))
                return FullDisk(f, room)
            return f

        monkeypatch.setattr(neuralsurf.atomic, "open", fake_open, raising=False)
        return partial

    return fill


@pytest.fixture
def unwritable(monkeypatch):
    """Make a folder refuse new files; returns the words the error must use."""

    def lock(folder: Path) -> str:
        folder.mkdir(parents=True, exist_ok=True)
        if os.geteuid() != 0:
            folder.chmod(stat.S_IRUSR | stat.S_IXUSR)
            cleanup.append(folder)
            return "permission denied"
        real = tempfile.mkstemp

        def mkstemp(*args, dir=None, **kwargs):
            if dir is not None and Path(dir).resolve().is_relative_to(folder.resolve()):
                raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), str(dir))
            return real(*args, dir=dir, **kwargs)

        monkeypatch.setattr(tempfile, "mkstemp", mkstemp)
        return "permission denied"

    cleanup: list[Path] = []
    yield lock
    for folder in cleanup:
        folder.chmod(stat.S_IRWXU)


def one_line(capsys, rc: int, *fragments: str) -> str:
    out, err = capsys.readouterr()
    assert rc == 2, f"exit code {rc}; stdout: {out!r}; stderr: {err!r}"
    # The mesh command's progress bar is on stderr too (it ran before the write failed).
    lines = [line for line in err.strip().splitlines() if not line.startswith("marching cubes")]
    assert len(lines) == 1 and lines[0].startswith("neuralsurf: "), err
    for fragment in fragments:
        assert fragment in lines[0], f"{fragment!r} not in {lines[0]!r}"
    return lines[0]


def leftovers(root: Path) -> list[Path]:
    return [p for p in root.rglob("*") if ".tmp" in p.name or "write-check" in p.name]


# -- the atomic writer itself --------------------------------------------------------------


def test_a_full_disk_names_the_file_and_leaves_nothing(tmp_path, full_disk):
    partial = full_disk()
    target = tmp_path / "out" / "data.bin"
    with pytest.raises(NeuralsurfError) as info:
        atomic_write(target, b"x" * 10_000)
    assert str(info.value) == f"cannot write '{target}': {DISK_FULL}"
    assert len(partial) == 1  # the partial temporary file existed ...
    assert not partial[0].exists() and not target.exists()  # ... and is gone
    assert leftovers(tmp_path) == []


def test_a_full_disk_keeps_the_previous_file(tmp_path, full_disk):
    target = tmp_path / "data.bin"
    target.write_bytes(b"old")
    full_disk()
    with pytest.raises(NeuralsurfError, match="disk full"):
        atomic_write(target, b"new" * 1000)
    assert target.read_bytes() == b"old"


def test_torch_save_on_a_full_disk(tmp_path, full_disk):
    """torch.save re-raises the failed write as a RuntimeError; the ENOSPC behind it is found."""
    full_disk()
    with pytest.raises(NeuralsurfError, match="disk full"):
        atomic_write_bytes(tmp_path / "c.pt", lambda f: torch.save({"x": torch.zeros(1000)}, f))
    assert list(tmp_path.iterdir()) == []


def test_other_errors_of_the_writer_pass_through(tmp_path):
    def fail(f):
        f.write(b"half")
        raise ValueError("not an I/O problem")

    with pytest.raises(ValueError, match="not an I/O problem"):
        atomic_write_bytes(tmp_path / "x.bin", fail)
    assert list(tmp_path.iterdir()) == []


def test_check_writable(tmp_path, unwritable):
    check_writable(tmp_path / "new" / "deeper")  # the nearest existing parent is writable
    assert not (tmp_path / "new").exists()  # and nothing was created
    (tmp_path / "file").write_text("x")
    with pytest.raises(NeuralsurfError, match="is a file"):
        check_writable(tmp_path / "file" / "sub")
    words = unwritable(tmp_path / "locked")
    with pytest.raises(NeuralsurfError) as info:
        check_writable(tmp_path / "locked" / "run")
    assert "locked" in str(info.value) and words in str(info.value)
    assert leftovers(tmp_path) == []


# -- each command ----------------------------------------------------------------------------


def fit_args(run: Path) -> list[str]:
    args = ["fit", TINY_SCENE, "-o", str(run), "--iterations", "2", "--quiet", "--no-mesh"]
    args += tiny_args()
    return args


def test_fit_into_an_unwritable_folder_fails_before_training(tmp_path, capsys, unwritable):
    words = unwritable(tmp_path / "locked")
    run = tmp_path / "locked" / "run"
    one_line(capsys, call(fit_args(run)), "locked", words)
    assert not run.exists()


def test_fit_on_a_full_disk(tmp_path, capsys, full_disk):
    """The disk fills when the checkpoint is written: one line, no partial checkpoint."""
    partial = full_disk("checkpoint.pt", room=1000)
    run = tmp_path / "run"
    one_line(capsys, call(fit_args(run)), "checkpoint.pt", DISK_FULL)
    assert partial and not any(p.exists() for p in partial)
    assert not (run / "checkpoint.pt").exists()
    assert leftovers(tmp_path) == []


def test_mesh_into_an_unwritable_folder(tmp_path, capsys, trained, unwritable):
    words = unwritable(tmp_path / "locked")
    out = tmp_path / "locked" / "m.ply"
    before = snapshot(trained)
    one_line(capsys, call(["mesh", str(trained), "-o", str(out)]), "locked", words)
    assert not out.exists() and snapshot(trained) == before


def test_mesh_on_a_full_disk(tmp_path, capsys, trained, full_disk):
    partial = full_disk()
    out = tmp_path / "m.ply"
    one_line(capsys, call(["mesh", str(trained), "-o", str(out), "--block", "16"]), "m.ply")
    assert partial and not any(p.exists() for p in partial)
    assert not out.exists() and leftovers(tmp_path) == []


def test_render_into_an_unwritable_folder(tmp_path, capsys, trained, unwritable):
    words = unwritable(tmp_path / "locked")
    out = tmp_path / "locked" / "render"
    one_line(capsys, call(["render", str(trained), "-o", str(out)]), "locked", words)
    assert not out.exists()


def test_render_on_a_full_disk(tmp_path, capsys, trained, full_disk):
    full_disk()
    out = tmp_path / "render"
    line = one_line(capsys, call(["render", str(trained), "-o", str(out)]), DISK_FULL)
    assert "_rgb.png" in line
    assert [p for p in out.rglob("*") if p.is_file()] == [] and leftovers(tmp_path) == []


def test_eval_json_into_an_unwritable_folder(tmp_path, capsys, trained, unwritable):
    words = unwritable(tmp_path / "locked")
    mesh = trained / "mesh.ply"
    argv = ["eval", str(mesh), "--gt", str(mesh), "--json", str(tmp_path / "locked" / "m.json")]
    one_line(capsys, call(argv + ["--samples", "500"]), "locked", words)


def test_eval_on_a_full_disk(tmp_path, capsys, trained, full_disk):
    full_disk()
    mesh, out = trained / "mesh.ply", tmp_path / "metrics.json"
    argv = ["eval", str(mesh), "--gt", str(mesh), "--json", str(out), "--samples", "500"]
    one_line(capsys, call(argv), "metrics.json", DISK_FULL)
    assert not out.exists() and leftovers(tmp_path) == []


# -- GPU out of memory: the chunk halves and the result is the same --------------------------


def oom_above(limit: int, fn):
    """fn, but raising the CUDA out-of-memory error for more than ``limit`` rows."""
    calls = []

    def wrapped(x, *args, **kwargs):
        calls.append(len(x))
        if len(x) > limit:
            raise torch.cuda.OutOfMemoryError("CUDA out of memory. Tried to allocate 2.00 GiB")
        return fn(x, *args, **kwargs)

    wrapped.calls = calls
    return wrapped


def test_chunks_halve_on_out_of_memory_and_keep_the_size(capsys):
    chunks = Chunks(64, "points")
    data = torch.arange(200.0)
    fn = oom_above(10, lambda x: x * 2)
    parts = chunks.map(lambda a, b: fn(data[a:b]), len(data))
    torch.testing.assert_close(torch.cat(parts), data * 2)
    assert chunks.size == 8  # 64 -> 32 -> 16 -> 8
    assert max(n for n in fn.calls[3:]) <= 10  # after the three failures every chunk fits
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        "neuralsurf: out of GPU memory on 64 points at a time; retrying with 32",
        "neuralsurf: out of GPU memory on 32 points at a time; retrying with 16",
        "neuralsurf: out of GPU memory on 16 points at a time; retrying with 8",
    ]
    chunks.map(lambda a, b: fn(data[a:b]), len(data))  # a second call starts at 8: no message
    assert capsys.readouterr().err == ""


def test_chunks_give_up_at_the_minimum():
    fn = oom_above(0, lambda x: x)
    with pytest.raises(NeuralsurfError, match="out of GPU memory even with 1 rays at a time"):
        Chunks(16, "rays").map(lambda a, b: fn(torch.zeros(b - a)), 100)


def test_other_errors_are_not_retried():
    def fail(a, b):
        raise RuntimeError("a bug, not memory")

    with pytest.raises(RuntimeError, match="a bug"):
        Chunks(16, "rays").map(fail, 100)


def test_mesh_extraction_survives_out_of_memory(capsys):
    def sdf(x: torch.Tensor) -> torch.Tensor:
        return x.norm(dim=-1) - 0.5

    bounds = ((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0))
    expected = extract_mesh(sdf, bounds, 33, block=16, progress=False)
    capsys.readouterr()
    limited = oom_above(1000, sdf)
    mesh = extract_mesh(limited, bounds, 33, block=16, progress=False)
    np.testing.assert_array_equal(mesh.faces, expected.faces)
    np.testing.assert_array_equal(mesh.vertices, expected.vertices)
    assert max(limited.calls) > 1000 and "retrying with" in capsys.readouterr().err


def test_render_view_survives_out_of_memory(monkeypatch, capsys):
    import neuralsurf.render.image as image

    model = sphere_model()
    K = torch.tensor([[8.0, 0.0, 3.0], [0.0, 8.0, 2.5], [0.0, 0.0, 1.0]])
    c2w = torch.eye(4)
    c2w[2, 3] = -3.0
    expected = render_view(model, K, c2w, 6, 5, state(), SAMPLING, torch.ones(3), chunk=30)
    real = image.render_rays
    limited = oom_above(7, lambda o, *a, **k: real(model, o, *a, **k))
    monkeypatch.setattr(image, "render_rays", lambda model, o, *a, **k: limited(o, *a, **k))
    chunks = Chunks(30, "rays")
    r = render_view(model, K, c2w, 6, 5, state(), SAMPLING, torch.ones(3), chunk=chunks)
    for name in ("rgb", "normal", "depth", "opacity"):
        torch.testing.assert_close(getattr(r, name), getattr(expected, name))
    assert chunks.size == 7
    assert "out of GPU memory on 30 rays at a time; retrying with 15" in capsys.readouterr().err


def test_render_command_reports_when_even_one_ray_does_not_fit(
    tmp_path, capsys, trained, monkeypatch
):
    import neuralsurf.render.image as image

    never = oom_above(0, lambda o: None)
    monkeypatch.setattr(image, "render_rays", lambda model, o, *a, **k: never(o))
    out = tmp_path / "render"
    rc = call(["render", str(trained), "-o", str(out), "--max-views", "1"])
    _, err = capsys.readouterr()
    lines = err.strip().splitlines()
    assert rc == 2 and lines[-1].startswith("neuralsurf: out of GPU memory even with 1 rays")
    assert all("retrying with" in line for line in lines[:-1])
    assert not out.exists()


def test_written_files_get_ordinary_permissions(tmp_path):
    """The temporary file is private while it is written; the result is not."""
    atomic_write(tmp_path / "x.bin", b"x")
    mask = os.umask(0)
    os.umask(mask)
    assert stat.S_IMODE((tmp_path / "x.bin").stat().st_mode) == 0o666 & ~mask
