"""Records several writers update (study.json from a study's sweep threads, a sweep's record):
``write_json_atomic`` never renames another writer's temporary file away, and a reader sees one
whole record."""

from __future__ import annotations

import json
import threading

from grainfall.io.rundir import write_json_atomic


def test_concurrent_writers_of_one_record_never_fail_and_leave_one_whole_file(tmp_path):
    path = tmp_path / "study.json"
    errors: list[BaseException] = []
    start = threading.Barrier(8)

    def writer(k: int) -> None:
        start.wait()
        try:
            for i in range(200):
                write_json_atomic(path, {"writer": k, "i": i, "pad": "x" * 4096})
        except BaseException as e:  # noqa: BLE001 - any failure of a writer is the finding
            errors.append(e)

    threads = [threading.Thread(target=writer, args=(k,)) for k in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors[:3]
    rec = json.loads(path.read_text())
    assert rec["i"] == 199 and 0 <= rec["writer"] < 8
    assert [p.name for p in tmp_path.iterdir()] == ["study.json"]  # no temporary file left
