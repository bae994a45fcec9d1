"""A Zenoh router (the eclipse-zenoh package's, the same engine as zenohd and rmw_zenohd) for the
bridge's tests: listens on the endpoints given, prints "router up" and serves until SIGTERM.

    python zenoh_router.py --listen tcp/127.0.0.1:7447
"""

import argparse
import json
import signal
import threading

import zenoh


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--listen", action="append", required=True)
    args = ap.parse_args()
    conf = zenoh.Config()
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("listen/endpoints", json.dumps(args.listen))
    conf.insert_json5("scouting/multicast/enabled", "false")
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    with zenoh.open(conf) as session:
        print(f"router up {session.zid()}", flush=True)
        stop.wait()


if __name__ == "__main__":
    main()
