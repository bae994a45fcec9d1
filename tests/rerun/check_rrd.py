#!/usr/bin/env python3
"""Summarise an .rrd file with the pinned rerun-sdk: rows per entity and timelines.

Usage: check_rrd.py FILE.rrd [ENTITY ...]
Prints one JSON object:
  {"recordings": N, "blueprints": N,
   "entities": {"/cam/input/left": rows, ...},      # temporal rows, recording stores only:
                                                    # those of the entity's most written
                                                    # component (an image's buffer and its
                                                    # small components come in separate chunks)
   "static_entities": ["/cam/scene/camera", ...],
   "timelines": ["capture_time", "frame", "log_time"],
   "scalars": {"/cam/net/encoded_cost_iteration": [[frame, value], ...]}}
                                                    # the Scalars of each ENTITY named after
                                                    # the file, by frame
"""
import json
import sys

from rerun.experimental import RrdReader


def main() -> int:
    path, scalar_entities = sys.argv[1], set(sys.argv[2:])
    reader = RrdReader(path)
    recordings = reader.recordings()
    blueprints = reader.blueprints()
    # Rows holding each component, per entity.
    components: dict[str, dict[str, int]] = {}
    static: set[str] = set()
    timelines: set[str] = set()
    scalars: dict[str, list[list[float]]] = {entity: [] for entity in sorted(scalar_entities)}
    for chunk in (c for store in recordings for c in reader.stream(store=store)):
        names = list(chunk.timeline_names)
        if not names:
            static.add(chunk.entity_path)
            continue
        counts = components.setdefault(chunk.entity_path, {})
        batch = chunk.to_record_batch()
        if chunk.entity_path in scalar_entities:
            frames = batch.column("frame").cast("int64").to_pylist()
            values = batch.column("Scalars:scalars").to_pylist()
            scalars[chunk.entity_path].extend(
                [frame, value[0]] for frame, value in zip(frames, values) if value
            )
        for field, column in zip(batch.schema, batch.columns):
            meta = field.metadata or {}
            if meta.get(b"rerun:kind") != b"data":
                continue
            component = meta.get(b"rerun:component", field.name.encode()).decode()
            counts[component] = counts.get(component, 0) + len(column) - column.null_count
        timelines.update(names)
    entities = {entity: max(counts.values(), default=0) for entity, counts in components.items()}
    print(
        json.dumps(
            {
                "recordings": len(recordings),
                "blueprints": len(blueprints),
                "entities": dict(sorted(entities.items())),
                "static_entities": sorted(static),
                "timelines": sorted(timelines),
                "scalars": {entity: sorted(rows) for entity, rows in scalars.items()},
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
