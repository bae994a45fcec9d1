#!/usr/bin/env python3
"""Summarise an .rrd file with the pinned rerun-sdk: rows per entity and timelines.

Usage: check_rrd.py FILE.rrd
Prints one JSON object:
  {"recordings": N, "blueprints": N,
   "entities": {"/cam/input/left": rows, ...},      # temporal rows, recording stores only
   "static_entities": ["/cam/scene/camera", ...],
   "timelines": ["capture_time", "frame", "log_time"]}
"""
import json
import sys

from rerun.experimental import RrdReader


def main() -> int:
    path = sys.argv[1]
    reader = RrdReader(path)
    recordings = reader.recordings()
    blueprints = reader.blueprints()
    entities: dict[str, int] = {}
    static: set[str] = set()
    timelines: set[str] = set()
    for chunk in (c for store in recordings for c in reader.stream(store=store)):
        names = list(chunk.timeline_names)
        if not names:
            static.add(chunk.entity_path)
            continue
        entities[chunk.entity_path] = entities.get(chunk.entity_path, 0) + chunk.num_rows
        timelines.update(names)
    print(
        json.dumps(
            {
                "recordings": len(recordings),
                "blueprints": len(blueprints),
                "entities": dict(sorted(entities.items())),
                "static_entities": sorted(static),
                "timelines": sorted(timelines),
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
