"""Chaos soak of scvd: real processes, garbage, and a SIGKILL of a random peer every minute.

    .ci/venv.sh                       # the pinned venv (numpy, matplotlib, iceoryx2)
    cargo build --release --workspace --bins
    $(.ci/venv.sh)/bin/python benches/chaos_soak.py --minutes 30 --out /tmp/chaos

One `scvd serve` with streams a and b; four cameras (`scv stream --synthetic`, two per stream,
mixed sizes and rates); six subscribers (`scv watch`, three per stream) that come and go; one
garbage camera on stream a (this script with `--garbage`: random headers and lengths, through
the Python iceoryx2 binding); every `--kill-every` seconds one peer chosen at random (the daemon,
a camera, a subscriber or the garbage camera; the daemon a quarter of the time) is SIGKILLed and
restarted two seconds later.
Every 5 s it samples the daemon's RSS and the domain's /dev/shm files.

At the end: per camera the frames sent and how each was accounted for (answered by status,
overwritten in the queue, sent while no daemon ran, unanswered), the daemon's exit status on
SIGTERM, RSS and /dev/shm over time (`soak.png`) and everything as `soak.json` in `--out`.
A camera life ended by SIGKILL has no summary: its frames are counted from its per-frame lines
(sent = highest sequence + 1). Frames a SIGKILLed daemon held are unanswered by design
(docs/protocol.md, "Faults"); every other unanswered frame is a defect. Exit status 1 then, or
when the daemon did not exit 0 on SIGTERM.
"""

import argparse
import ctypes
import json
import os
import random
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "client" / "python"))

CAMERAS = [("a", "320x240", 5), ("a", "160x120", 10), ("b", "640x480", 2), ("b", "256x192", 4)]
SUBSCRIBERS = [("a",) for _ in range(3)] + [("b",) for _ in range(3)]
SEQ_LINE = re.compile(r"^seq\s+(\d+)\s+(\S+)")
SUMMARY = re.compile(
    r"frames sent (\d+) \(to no daemon: (\d+)\), answered ok (\d+) \(warm \d+\), dropped (\d+), "
    r"invalid (\d+), failed (\d+), overwritten in the queue (\d+), unanswered (\d+)"
)


def garbage(stream: str, rate: float) -> None:
    """Sends random frames on `stream` forever: random header fields and payload lengths."""
    import iceoryx2 as iox2

    import scv_protocol as scv

    node = scv.create_node("chaos-garbage", os.environ.get("SCV_DOMAIN"))
    name = iox2.ServiceName.new(f"scv/{stream}/frames")
    service = scv.open_with_retry(
        lambda: node.service_builder(name).publish_subscribe(iox2.Slice[ctypes.c_uint8]).user_header(scv.FrameHeader).open()
    )
    event = scv.open_with_retry(lambda: node.service_builder(name).event().open())
    publisher = service.publisher_builder().initial_max_slice_len(1 << 16).create()
    notifier = event.notifier_builder().default_event_id(iox2.EventId.new(scv.EVENT_FRAME_READY)).create()
    rng = random.Random(os.getpid())
    sequence = 0
    while True:
        length = rng.choice([0, 1, 7, 100, 4096, 18432, rng.randrange(1 << 16)])
        sample = publisher.loan_slice_uninit(max(length, 1))
        header = sample.user_header().contents
        header.protocol_version = rng.choice([1, 1, 1, 0, 2, rng.getrandbits(32)])
        header.pixel_format = rng.choice([1, 2, 3, 0, 9])
        header.width = rng.choice([0, 1, 64, 96, 5000, rng.getrandbits(32)])
        header.height = rng.choice([0, 1, 48, 64, 5000, rng.getrandbits(32)])
        header.row_stride_bytes = rng.choice([0, 64, 192, 288, rng.getrandbits(32)])
        header.flags = rng.choice([0, 0, 1, rng.getrandbits(32)])
        header.sequence = sequence if rng.random() < 0.9 else rng.getrandbits(64)
        now = time.monotonic_ns()
        header.capture_time_nanos = rng.choice([now, 0, rng.getrandbits(64)])
        header.send_time_nanos = now
        header.right_offset_bytes = rng.choice([length // 2, 0, rng.getrandbits(64)])
        sample.assume_init().send()
        notifier.notify()
        sequence += 1
        time.sleep(1.0 / rate)


class Peer:
    """One restartable child process; each life writes its own output file."""

    def __init__(self, label, argv_fn, out_dir, env):
        self.label, self.argv_fn, self.out_dir, self.env = label, argv_fn, out_dir, env
        self.lives = []  # (path, how it ended)
        self.proc = None

    def start(self):
        path = self.out_dir / f"{self.label}-{len(self.lives)}.out"
        handle = open(path, "w")
        self.proc = subprocess.Popen(self.argv_fn(), stdout=handle, stderr=subprocess.STDOUT, env=self.env)
        self.lives.append([path, "running"])

    def alive(self):
        return self.proc is not None and self.proc.poll() is None

    def kill9(self):
        if self.alive():
            self.proc.kill()
            self.proc.wait()
            self.lives[-1][1] = "SIGKILL"

    def reap(self):
        if self.proc is not None and self.proc.poll() is not None and self.lives[-1][1] == "running":
            self.lives[-1][1] = f"exit {self.proc.returncode}"


def shm_bytes(domain):
    total, files = 0, 0
    for entry in os.scandir("/dev/shm"):
        if entry.name.startswith(f"{domain}_"):
            try:
                total += entry.stat().st_size
                files += 1
            except FileNotFoundError:
                pass
    return total, files


def rss_mib(pid):
    try:
        for line in open(f"/proc/{pid}/status"):
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except FileNotFoundError:
        return None
    return None


def account(peer):
    """What a camera's lives say: sent and how each frame was accounted for."""
    total = dict(sent=0, answered_ok=0, dropped=0, invalid=0, failed=0, overwritten=0, no_daemon=0, unanswered=0,
                 killed_lives=0, lives=len(peer.lives))
    for path, ended in peer.lives:
        text = Path(path).read_text(errors="replace")
        summary = SUMMARY.search(text)
        if summary:
            sent, no_daemon, ok, dropped, invalid, failed, overwritten, unanswered = map(int, summary.groups())
        else:
            statuses = {}
            top = -1
            for line in text.splitlines():
                m = SEQ_LINE.match(line)
                if m:
                    top = max(top, int(m.group(1)))
                    statuses[m.group(2)] = statuses.get(m.group(2), 0) + 1
            sent = top + 1
            ok, dropped = statuses.get("ok", 0), statuses.get("dropped", 0)
            invalid, failed = statuses.get("invalid-frame", 0), statuses.get("engine-error", 0)
            overwritten = no_daemon = 0
            unanswered = max(0, sent - ok - dropped - invalid - failed)
            total["killed_lives"] += 1
        for key, value in dict(sent=sent, answered_ok=ok, dropped=dropped, invalid=invalid, failed=failed,
                               overwritten=overwritten, no_daemon=no_daemon, unanswered=unanswered).items():
            total[key] += value
    return total


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--minutes", type=float, default=30)
    parser.add_argument("--kill-every", type=float, default=60, help="seconds between SIGKILLs")
    parser.add_argument("--out", type=Path, default=Path("/tmp/scv-chaos"))
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--garbage", metavar="STREAM", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.garbage:
        garbage(args.garbage, rate=5.0)
        return 0

    target = Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target")) / "release"
    scvd, scv = str(target / "scvd"), str(target / "scv")
    args.out.mkdir(parents=True, exist_ok=True)
    domain = f"chaos{os.getpid()}"
    env = dict(os.environ, SCV_DOMAIN=domain, IOX2_LOG_LEVEL="Warn")
    rng = random.Random(args.seed)
    start = time.monotonic()
    end = start + args.minutes * 60

    daemon = Peer("scvd", lambda: [scvd, "serve", "--model", str(ROOT / "models" / "fast.safetensors"),
                                   "--stream", "a", "--stream", "b", "--threads", str(args.threads),
                                   "--max-cameras", "3", "--max-subscribers", "6",
                                   "--initial-size", "640x480"], args.out, env)
    daemon.start()
    time.sleep(3)

    def camera_argv(stream, size, rate):
        return lambda: [scv, "stream", "--stream", stream, "--synthetic", "--size", size, "--rate", str(rate),
                        "--seconds", str(max(1, int(end - time.monotonic()))), "--wait", "30"]

    cameras = [Peer(f"camera{i}-{s}-{size}-{rate}fps", camera_argv(s, size, rate), args.out, env)
               for i, (s, size, rate) in enumerate(CAMERAS)]
    garbage_peer = Peer("garbage-a", lambda: [sys.executable, __file__, "--garbage", "a"], args.out, env)
    subscribers = [Peer(f"subscriber{i}-{s}", (lambda s=s: [scv, "watch", "--stream", s, "--seconds",
                                                             str(rng.randint(10, 90)), "--wait", "30"]), args.out, env)
                   for i, (s,) in enumerate(SUBSCRIBERS)]
    for peer in cameras + [garbage_peer] + subscribers:
        peer.start()

    samples, kills, restarts = [], [], []
    next_kill = start + args.kill_every
    next_sample = start
    while time.monotonic() < end:
        now = time.monotonic()
        for peer in subscribers:
            peer.reap()
            if not peer.alive() and rng.random() < 0.2:
                peer.start()
        for peer in [daemon, garbage_peer] + cameras:
            peer.reap()
        for when, peer in list(restarts):
            if now >= when:
                restarts.remove((when, peer))
                if peer is not daemon and peer in cameras and end - now < 5:
                    continue
                peer.start()
        if now >= next_kill:
            # The daemon a quarter of the time (it is the peer whose death tests the most), else
            # any other live peer.
            others = [p for p in [garbage_peer] + cameras + subscribers if p.alive()]
            victim = daemon if daemon.alive() and (rng.random() < 0.25 or not others) else rng.choice(others)
            victim.kill9()
            kills.append((now - start, victim.label))
            restarts.append((now + 2, victim))
            print(f"{now - start:7.1f} s: SIGKILL {victim.label}", flush=True)
            next_kill += args.kill_every
        if now >= next_sample:
            shm, files = shm_bytes(domain)
            rss = rss_mib(daemon.proc.pid) if daemon.alive() else None
            samples.append(dict(t=now - start, rss_mib=rss, shm_mib=shm / 2**20, shm_files=files))
            next_sample += 5
        time.sleep(0.5)

    # Cameras end by themselves (--seconds); give them time to print their summaries.
    deadline = time.monotonic() + 60
    for peer in cameras:
        while peer.alive() and time.monotonic() < deadline:
            time.sleep(0.5)
        peer.reap()
        peer.kill9()
    for peer in subscribers + [garbage_peer]:
        peer.kill9()
        peer.reap()
    daemon.proc.send_signal(signal.SIGTERM)
    try:
        daemon_exit = daemon.proc.wait(timeout=60)
    except subprocess.TimeoutExpired:
        daemon.kill9()
        daemon_exit = "hung"
    daemon.reap()
    time.sleep(1)
    leftover, leftover_files = shm_bytes(domain)

    report = dict(
        minutes=args.minutes, kill_every_s=args.kill_every, domain=domain, daemon_exit_on_sigterm=daemon_exit,
        daemon_lives=[ended for _, ended in daemon.lives], kills=kills,
        cameras={p.label: account(p) for p in cameras},
        subscriber_lives=sum(len(p.lives) for p in subscribers), garbage_lives=len(garbage_peer.lives),
        samples=samples, shm_left_after_exit=dict(bytes=leftover, files=leftover_files),
        cpu=open("/proc/cpuinfo").read().split("model name")[1].split("\n")[0].strip(": "),
    )
    daemon_kills = sum(1 for _, label in kills if label == "scvd")
    for label, c in report["cameras"].items():
        accounted = c["answered_ok"] + c["dropped"] + c["invalid"] + c["failed"] + c["overwritten"] + c["no_daemon"]
        print(f"{label}: sent {c['sent']}, ok {c['answered_ok']}, dropped {c['dropped']}, invalid {c['invalid']}, "
              f"failed {c['failed']}, overwritten {c['overwritten']}, to no daemon {c['no_daemon']}, "
              f"accounted {accounted}, unanswered {c['unanswered']} ({c['lives']} lives, {c['killed_lives']} killed)")
    rss = [s["rss_mib"] for s in samples if s["rss_mib"] is not None]
    print(f"daemon: {len(daemon.lives)} lives ({daemon_kills} SIGKILLs), exit on SIGTERM {daemon_exit}; "
          f"RSS {min(rss):.0f}..{max(rss):.0f} MiB; /dev/shm {min(s['shm_mib'] for s in samples):.1f}.."
          f"{max(s['shm_mib'] for s in samples):.1f} MiB; left after exit {leftover_files} files")
    (args.out / "soak.json").write_text(json.dumps(report, indent=1))
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(9, 4))
        t = [s["t"] / 60 for s in samples]
        ax.plot(t, [s["rss_mib"] if s["rss_mib"] is not None else float("nan") for s in samples], label="daemon RSS (MiB)")
        ax.plot(t, [s["shm_mib"] for s in samples], label="domain /dev/shm (MiB)")
        for when, label in kills:
            ax.axvline(when / 60, color="red" if label == "scvd" else "grey", alpha=0.4, lw=0.8)
        ax.set_xlabel("minutes (vertical lines: SIGKILL; red: the daemon)")
        ax.legend()
        fig.tight_layout()
        fig.savefig(args.out / "soak.png", dpi=100)
    except ImportError:
        pass
    # What kills may take: a SIGKILLed daemon holds at most 2 queued + 1 computing frames per
    # camera, plus the frames of the 50 ms before a camera sees its port dead; a SIGKILLed camera
    # loses the answers to its frames in flight (at most 3).
    over = {}
    for label, c in report["cameras"].items():
        bound = daemon_kills * 4 + c["killed_lives"] * 3
        if c["unanswered"] > bound:
            over[label] = (c["unanswered"], bound)
    report["unanswered_over_bound"] = over
    (args.out / "soak.json").write_text(json.dumps(report, indent=1))
    print("unanswered beyond what the kills explain:", over or "none")
    return 1 if daemon_exit != 0 or over else 0


if __name__ == "__main__":
    sys.exit(main())
