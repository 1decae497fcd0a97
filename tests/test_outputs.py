"""Result sets written all or nothing: commit, failure, Ctrl-C, modes, the --out check."""

import os
import signal

import pytest

from prioqp_jax.outputs import (
    OutputSet,
    OutputWriteError,
    check_output_dir,
    output_set,
)


def listing(d):
    return sorted(p.name for p in d.iterdir())


@pytest.fixture
def previous(tmp_path):
    """A directory holding a previous result set (a.json, b.png)."""
    (tmp_path / "a.json").write_bytes(b'{"old": true}')
    (tmp_path / "b.png").write_bytes(b"old figure")
    return tmp_path


def test_commit_replaces_every_target_and_leaves_no_temporaries(previous):
    with output_set() as outs:
        outs.write_json(previous / "a.json", {"new": 1})
        tmp = outs.path(previous / "b.png")
        assert tmp.parent == previous and tmp.suffix == ".png"  # writers pick the format
        tmp.write_bytes(b"new figure")
        outs.write_text(previous / "sub" / "c.md", "table\n")
        # nothing is replaced before the block ends
        assert (previous / "a.json").read_bytes() == b'{"old": true}'
    assert (previous / "a.json").read_text() == '{"new": 1}'
    assert (previous / "b.png").read_bytes() == b"new figure"
    assert (previous / "sub" / "c.md").read_text() == "table\n"
    assert listing(previous) == ["a.json", "b.png", "sub"]
    assert outs.targets == [previous / "a.json", previous / "b.png", previous / "sub" / "c.md"]


@pytest.mark.parametrize("error", [OSError(28, "No space left on device"), KeyboardInterrupt])
def test_a_failure_after_some_files_leaves_the_previous_set(previous, error):
    with pytest.raises(type(error) if isinstance(error, OSError) else error):
        with output_set() as outs:
            outs.write_json(previous / "a.json", {"new": 1})
            outs.path(previous / "b.png").write_bytes(b"half a fig")
            raise error
    assert (previous / "a.json").read_bytes() == b'{"old": true}'
    assert (previous / "b.png").read_bytes() == b"old figure"
    assert listing(previous) == ["a.json", "b.png"]


def test_a_failing_write_is_an_output_error_and_replaces_nothing(previous, monkeypatch):
    real_open = open

    def full_disk(path, mode="r", *a, **k):
        if "w" in mode and ".tmp" in os.fspath(path):
            raise OSError(28, "No space left on device")
        return real_open(path, mode, *a, **k)

    monkeypatch.setattr("builtins.open", full_disk)
    with pytest.raises(OutputWriteError, match="a.json.*No space left"):
        with output_set() as outs:
            outs.write_json(previous / "a.json", {"new": 1})
    monkeypatch.undo()
    assert (previous / "a.json").read_bytes() == b'{"old": true}'
    assert listing(previous) == ["a.json", "b.png"]


def test_files_get_the_mode_of_a_plain_open(tmp_path):
    (tmp_path / "plain").write_text("x")
    with output_set() as outs:
        outs.write_text(tmp_path / "atomic", "x")
    assert (tmp_path / "atomic").stat().st_mode == (tmp_path / "plain").stat().st_mode


def test_ctrl_c_during_the_renames_is_delivered_after_them(tmp_path, monkeypatch):
    renamed = []
    real_replace = os.replace

    def replace(src, dst):
        if not renamed:
            os.kill(os.getpid(), signal.SIGINT)  # arrives while the set is half renamed
        renamed.append(dst)
        real_replace(src, dst)

    monkeypatch.setattr(os, "replace", replace)
    # Python's own Ctrl-C handler, whatever the test worker had installed
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.raises(KeyboardInterrupt):
            with output_set() as outs:
                for name in ("a", "b", "c"):
                    outs.write_text(tmp_path / name, name)
    finally:
        signal.signal(signal.SIGINT, previous)
    assert [p.read_text() for p in sorted(tmp_path.iterdir())] == ["a", "b", "c"]


def test_an_enclosing_set_is_joined_and_committed_by_its_owner(tmp_path):
    outer = OutputSet()
    with output_set(outer) as outs:
        assert outs is outer
        outs.write_text(tmp_path / "a", "a")
    assert not (tmp_path / "a").exists()  # the owner has not committed yet
    outer.commit()
    assert (tmp_path / "a").read_text() == "a"
    with pytest.raises(ValueError, match="already committed"):
        outer.path(tmp_path / "b")


def test_a_target_written_twice_is_refused(tmp_path):
    with pytest.raises(ValueError, match="twice"), output_set() as outs:
        outs.write_text(tmp_path / "a", "1")
        outs.write_text(tmp_path / "a", "2")
    assert listing(tmp_path) == []


def test_check_output_dir(tmp_path):
    (tmp_path / "file").write_text("x")
    for bad, match in [("", "empty"), (str(tmp_path / "file"), "not a directory"),
                       (str(tmp_path / "file" / "sub"), "not a directory"),
                       ("/proc/prioqp-test/out", "not a writable directory")]:
        with pytest.raises(ValueError, match=match) as e:
            check_output_dir(bad)
        assert str(e.value).startswith("--out") and "\n" not in str(e.value)
    new = check_output_dir(tmp_path / "new" / "dir")
    assert new.is_dir() and listing(new) == []  # the probe file is gone
