"""Writes that are whole: a full disk, a file size limit or a record that cannot be written leaves the old
artifacts as they were, with one line.

Real caches (the tiny world, preprocessed and pretrained once per test run), real CLI calls, and `schedcp`
as a real subprocess where a test kills, limits or races it."""

from __future__ import annotations

import contextlib
import errno
import shutil
import subprocess

import pytest
import torch
from _helpers import one_line_error
from robust import DS, REPO, SCHEDCP, cli, env, features_file, ok


def _enospc(*a, **k):
    raise OSError(errno.ENOSPC, "No space left on device")


def _file_size_limit(kib: int):
    import resource

    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (kib * 1024, resource.RLIM_INFINITY))
    return limit


@pytest.mark.parametrize("stage", ["preprocess", "train", "eval", "case_study", "h5py", "features"])
def test_disk_full_is_one_line_and_loses_nothing(cache, monkeypatch, stage):
    """A full disk while a stage writes: one line, the previous artifact intact, no temporary left; once there is
    space again, the same command completes (eval, pretrain)."""
    ddir = cache / DS
    if stage == "features":  # HDF5 does not survive a full disk: the writer stops while there is room to close
        import schedcp_cli.io as io_mod

        usage = shutil.disk_usage(cache)
        monkeypatch.setattr(io_mod.shutil, "disk_usage", lambda p: usage._replace(free=4 << 20))
        args, keep = ["pretrain", "--preset", "tiny", "--seed", "4", "--epochs", "1", "--max-steps", "2"], \
            features_file(cache)
    elif stage == "preprocess":
        from schedcp_cli.data import frames as frames_mod

        monkeypatch.setattr(frames_mod.FramesWriter, "add_frame", _enospc)
        args, keep = ["preprocess", "--preset", "tiny", "--force"], ddir / "frames.h5"
    elif stage == "h5py":  # the HDF5 library's own message of a full disk (no errno)
        from schedcp_cli.data import frames as frames_mod

        def h5_full(*a, **k):
            raise OSError("Can't write data (file write failed: time = x, errno = 28, error message = "
                          "'No space left on device')")

        monkeypatch.setattr(frames_mod.FramesWriter, "add_frame", h5_full)
        args, keep = ["preprocess", "--preset", "tiny", "--force"], ddir / "frames.h5"
    elif stage == "train":
        monkeypatch.setattr(torch, "save", _enospc)
        args, keep = ["train", "--episodes", "200", "--name", "a", "--dataset", DS], \
            ddir / "agents" / "a" / "seed_0" / "checkpoint.pt"
    else:  # eval, case study: their results (JSON) meet a full disk
        if stage == "eval":
            ok(cli(cache, "eval", "--bandwidth", "300kHz", "--methods", "max_rate", "--dataset", DS))
        import schedcp_cli.io as io_mod

        real = io_mod.atomic_path

        @contextlib.contextmanager
        def full(path):
            with real(path) as tmp:
                yield tmp
                if str(path).endswith(".json"):
                    raise OSError(errno.ENOSPC, "No space left on device")

        monkeypatch.setattr(io_mod, "atomic_path", full)
        if stage == "eval":
            args, keep = ["eval", "--bandwidth", "300kHz", "--methods", "round_robin", "--dataset", DS], \
                ddir / "results" / "eval.json"
        else:
            args, keep = ["case-study", "--methods", "round_robin", "--dataset", DS], \
                ddir / "results" / "case_study.json"
    before = keep.read_bytes()
    detector = (ddir / "detector" / "detector.pt").read_bytes()
    r = cli(cache, *args)
    one_line_error(r, "no space left on device")
    assert keep.read_bytes() == before  # the previous artifact is intact
    # and the working detector with it (pretrain replaced detector.pt before its features failed)
    assert (ddir / "detector" / "detector.pt").read_bytes() == detector
    assert not (ddir / "detector" / ".detector.next.pt").exists()
    assert not list(ddir.rglob(".*.tmp"))  # and no temporary is left
    if stage in ("eval", "features"):  # space again: the same command completes
        monkeypatch.undo()
        ok(cli(cache, *args))
        assert not list(ddir.rglob(".*.tmp"))
        if stage == "eval":
            assert keep.read_bytes() != before
        else:  # the new detector's features in place of the earlier ones
            assert features_file(cache).name != keep.name and not keep.exists()


@pytest.mark.parametrize("stage, kib", [("preprocess", 200), ("pretrain", 150), ("pretrain", 1000)])
def test_a_file_size_limit_is_one_line_and_keeps_the_old_artifacts(cache, tmp_path, stage, kib):
    """``ulimit -f``: the write that meets it stops with one line, nothing half-written is left, and the previous
    frames cache (or features cache) is still there (150 KiB stops pretrain at its checkpoint, 1 MiB at its
    features)."""
    if stage == "preprocess":
        root = tmp_path / "fresh"
        args = ["preprocess", "--preset", "tiny"]
    else:
        root = cache
        args = ["pretrain", "--preset", "tiny", "--dataset", DS, "--seed", "5", "--epochs", "1", "--max-steps", "2"]
    before = sorted(p.name for p in (root / DS).glob("*.h5")) if root.exists() else []
    p = subprocess.run([*SCHEDCP, *args, "--cache", str(root)], cwd=REPO, env=env(), capture_output=True, text=True,
                       preexec_fn=_file_size_limit(kib), timeout=600)
    out = p.stdout + p.stderr
    assert p.returncode == 2, out
    assert "Traceback" not in out and "the file-size limit" in out and "(ulimit -f)" in out, out
    assert not list((root / DS).rglob("*.tmp")), list((root / DS).rglob("*.tmp"))
    assert sorted(p.name for p in (root / DS).glob("*.h5")) == before


@pytest.mark.parametrize("stage, fails", [
    ("eval", ".json"), ("eval", ".csv"), ("observations", ".png"), ("observations", ".json"),
    ("case-study", ".json"),
])
def test_a_stage_whose_record_cannot_be_written_leaves_its_other_results_as_they_were(cache, monkeypatch, stage,
                                                                                     fails):
    """A multi-file stage is one commit (io.committed_together): its figures, its record and the table derived from
    it replace the old ones together, so a write that fails anywhere (a full disk) leaves every earlier result file
    and figure as it was, and no temporary behind. Before, the figures (and eval.json, failing at the table) were
    replaced first."""
    import schedcp_cli.io as io_mod

    args = {"eval": ["eval", "--bandwidth", "300kHz", "--methods", "round_robin", "--dataset", DS],
            "observations": ["observations", "--dataset", DS],
            "case-study": ["case-study", "--methods", "round_robin", "--dataset", DS]}[stage]
    ok(cli(cache, *args))

    def files() -> dict[str, bytes]:
        return {str(p.relative_to(cache)): p.read_bytes() for sub in ("results", "figures")
                for p in sorted((cache / DS / sub).iterdir()) if p.is_file()}

    before = files()
    real = io_mod.atomic_path

    @contextlib.contextmanager
    def full(path):
        with real(path) as tmp:
            yield tmp
            if str(path).endswith(fails):
                raise OSError(errno.ENOSPC, "No space left on device")

    import schedcp_cli.figures as figures_mod
    import schedcp_cli.study.eval_outputs as eval_outputs_mod

    for mod in (io_mod, figures_mod, eval_outputs_mod):  # (each binds it at its import)
        monkeypatch.setattr(mod, "atomic_path", full)
    other = {"eval": ["--bandwidth", "200kHz"], "observations": ["--xi", "0.002"],
             "case-study": ["--bandwidth", "50kHz"]}[stage]  # results that differ
    one_line_error(cli(cache, *args, *other), "no space left on device")
    assert files() == before
    assert not list((cache / DS).rglob("*.tmp"))


def test_files_committed_together_replace_the_old_ones_together_or_not_at_all(tmp_path):
    from schedcp_cli.io import atomic_path, committed_together, written

    a, b = tmp_path / "a.txt", tmp_path / "b.txt"
    a.write_text("old a")
    b.write_text("old b")
    with pytest.raises(RuntimeError), committed_together():
        with atomic_path(a) as tmp:
            tmp.write_text("new a")
        assert a.read_text() == "old a" and written(a).read_text() == "new a"  # pending until the block succeeds
        raise RuntimeError("the stage failed after its first file")
    assert (a.read_text(), b.read_text()) == ("old a", "old b") and sorted(tmp_path.iterdir()) == [a, b]
    with committed_together():
        with atomic_path(a) as tmp:
            tmp.write_text("new a")
        with committed_together():  # nested: commits with the outermost
            with atomic_path(b) as tmp:
                tmp.write_text("new b")
        assert (a.read_text(), b.read_text()) == ("old a", "old b")
    assert (a.read_text(), b.read_text()) == ("new a", "new b") and sorted(tmp_path.iterdir()) == [a, b]
    assert written(a) == a  # no block open: the path itself
