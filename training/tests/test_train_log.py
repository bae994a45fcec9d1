"""The run log of a resumed training run holds every step once; the lr schedule."""
import argparse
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


def test_learning_rate_warms_up_halves_and_anneals_by_cosine():
    args = argparse.Namespace(
        lr=4e-4, warmup=200, lr_halflife=30000, anneal_start=None, anneal_steps=4000,
        anneal_min_frac=0.03)
    assert abs(train.learning_rate(args, 0) - 4e-4 / 200) < 1e-15
    assert abs(train.learning_rate(args, 30000) - 2e-4) < 1e-12
    args.anneal_start = 20000
    before = train.learning_rate(args, 19999)
    base = 4e-4 * 0.5 ** (20000 / 30000)
    assert abs(train.learning_rate(args, 20000) - base) < 1e-12
    mid = 4e-4 * 0.5 ** (22000 / 30000) * (0.03 + 0.97 * 0.5)
    assert abs(train.learning_rate(args, 22000) - mid) < 1e-12
    end = 4e-4 * 0.5 ** (24000 / 30000) * 0.03
    assert abs(train.learning_rate(args, 24000) - end) < 1e-12
    assert abs(train.learning_rate(args, 26000) - 4e-4 * 0.5 ** (26000 / 30000) * 0.03) < 1e-12
    assert before > train.learning_rate(args, 21000) > train.learning_rate(args, 23000)


def test_sigterm_stops_a_run_with_its_final_checkpoint(tmp_path):
    """A signal ends the run after the current step: final validation, checkpoint, end record."""
    import os
    import signal
    import subprocess
    import time

    env = dict(os.environ, SCV_RUNS_DIR=str(tmp_path), PYTHONUNBUFFERED="1")
    cmd = [sys.executable, str(Path(train.__file__)), "--config", "fast", "--name", "sig",
           "--minutes", "10", "--no-progress", "--val-size", "1", "--schedule", "0:1x32x64",
           "--log-every", "1"]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, start_new_session=True)
    log = tmp_path / "sig" / "log.jsonl"
    deadline = time.time() + 120
    try:
        # Wait for a few training steps, then ask it to stop.
        while time.time() < deadline:
            if log.exists() and sum('"train"' in line for line in log.read_text().splitlines()) >= 2:
                break
            assert proc.poll() is None, proc.stdout.read()
            time.sleep(0.2)
        # The whole process group, data worker included (as `pkill -f` or a terminal does).
        os.killpg(proc.pid, signal.SIGTERM)
        out, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, out
    assert "stopping after this step" in out
    recs = [json.loads(line) for line in log.read_text().splitlines()]
    assert recs[-1]["type"] == "end"
    ck = train.load_checkpoint(tmp_path / "sig" / "ckpt.pt")
    assert ck["step"] == recs[-1]["step"] >= 2
