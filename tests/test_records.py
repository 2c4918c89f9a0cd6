"""`records.atomic_write`: whole files with the mode a plain `open` gives, or the old file."""

import os

import pytest

from jaxgrasp import records


def test_atomic_write_gives_the_mode_of_a_plain_open(tmp_path):
    plain = tmp_path / "plain.json"
    plain.write_text("{}")
    for umask in (0o022, 0o077):
        old = os.umask(umask)
        try:
            plain.unlink()
            plain.write_text("{}")
            path = records.write_json(tmp_path / f"record-{umask:o}.json", {"a": 1})
        finally:
            os.umask(old)
        assert oct(path.stat().st_mode & 0o777) == oct(plain.stat().st_mode & 0o777)
        assert path.read_text().strip().startswith("{")
    path.chmod(0o640)  # a file rewritten keeps its mode, as with a plain open
    records.write_json(path, {"a": 2})
    assert oct(path.stat().st_mode & 0o777) == oct(0o640)


def test_interrupted_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path):
    path = records.write_json(tmp_path / "plan.json", {"old": True})
    before = path.read_text()

    def fail(f):
        f.write("{partial")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        records.atomic_write(path, fail)
    assert path.read_text() == before
    assert [p.name for p in tmp_path.iterdir()] == ["plan.json"]
