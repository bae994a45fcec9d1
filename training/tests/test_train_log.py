"""The run log of a resumed training run holds every step once."""
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import train  # noqa: E402


def test_trim_log_drops_the_records_past_the_checkpoint(tmp_path):
    log = tmp_path / "log.jsonl"
    recs = [{"type": "train", "step": s} for s in range(1, 11)] + [{"type": "val", "step": 10}]
    log.write_text("".join(json.dumps(r) + "\n" for r in recs))
    assert train.trim_log(log, 6) == 5
    kept = [json.loads(line) for line in log.read_text().splitlines()]
    assert [r["step"] for r in kept] == [1, 2, 3, 4, 5, 6]
    # Nothing past the step: the file is left as it is.
    assert train.trim_log(log, 6) == 0
    assert train.trim_log(tmp_path / "missing.jsonl", 3) == 0
