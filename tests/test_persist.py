"""State files: atomic writes (also from several threads at once) and a corrupt file set aside."""

from __future__ import annotations

import threading

from companion.persist import atomic_write_json, load_json


def test_concurrent_writers_leave_one_whole_file(tmp_path):
    path = tmp_path / "state" / "f.json"

    def writer(k: int) -> None:
        for i in range(100):
            atomic_write_json(path, {"k": k, "i": i})

    threads = [threading.Thread(target=writer, args=(k,)) for k in range(4)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    data = load_json(path)
    assert data["i"] == 99 and data["k"] in range(4)
    assert [p.name for p in path.parent.iterdir()] == ["f.json"]  # no temporary file left behind


def test_a_corrupt_file_is_set_aside_not_used(tmp_path, capsys):
    path = tmp_path / "params.json"
    path.write_text('{"version": 1, "data": {"NMPC_HORIZON": 2')  # cut short, as by a crash mid-write
    assert load_json(path) is None
    assert not path.exists() and (tmp_path / "params.json.bad").exists()
    assert "set aside" in capsys.readouterr().err
    assert load_json(tmp_path / "missing.json") is None
