"""Atomic writes: a failure mid-write leaves the previous file whole and no temp file behind."""

from __future__ import annotations

import os

import pytest

from microtraffic.atomic import atomic_open


def test_failed_write_keeps_the_old_file(tmp_path):
    target = tmp_path / "report.json"
    with atomic_open(target, "w") as f:
        f.write("old")
    with pytest.raises(RuntimeError, match="boom"):
        with atomic_open(target, "w") as f:
            f.write("half-")
            raise RuntimeError("boom")
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["report.json"]
    umask = os.umask(0)
    os.umask(umask)
    assert target.stat().st_mode & 0o777 == 0o666 & ~umask  # as open() would, not mkstemp's 0600


def test_bad_mode():
    with pytest.raises(ValueError, match="mode='a'"):
        with atomic_open("x", "a"):
            pass
