"""The suite's own compilation cache: its folder is capped by deleting the oldest-written
entries when a session starts."""

import os

from conftest import prune_cache


def test_prune_cache_deletes_the_oldest_files_beyond_the_cap(tmp_path):
    sizes = {"a": 300, "b": 200, "c": 100, "d": 50}  # written in this order
    for age, (name, size) in enumerate(sizes.items()):
        f = tmp_path / name
        f.write_bytes(b"x" * size)
        os.utime(f, (1_000 + age, 1_000 + age))
    assert prune_cache(tmp_path, 400) == 300  # a alone goes: 350 left
    assert sorted(p.name for p in tmp_path.iterdir()) == ["b", "c", "d"]
    assert prune_cache(tmp_path, 400) == 0
    assert prune_cache(tmp_path, 100) == 300  # then b and c: 50 left
    assert [p.name for p in tmp_path.iterdir()] == ["d"]
    assert prune_cache(tmp_path / "absent", 0) == 0
