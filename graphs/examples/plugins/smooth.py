#!/usr/bin/env python3
"""A faceflow process plugin: smooths per-frame feature vectors over time.

Reads a `features` table (subject, frame, values) as an Arrow IPC stream on stdin,
replaces each frame's vector by the mean of the frames within `radius` of it (same
subject, by frame number), and writes the result as an Arrow IPC stream on stdout.
Parameters arrive as JSON in FACEFLOW_PARAMS. Needs only pyarrow.
"""
import json
import os
import sys

import pyarrow as pa
import pyarrow.ipc as ipc


def main() -> None:
    params = json.loads(os.environ.get("FACEFLOW_PARAMS", "{}"))
    radius = int(params.get("radius", 2))
    if radius < 0:
        sys.exit(f"smooth.py: radius must be >= 0, got {radius}")
    table = ipc.open_stream(sys.stdin.buffer).read_all()
    subjects = table.column("subject").to_pylist()
    frames = table.column("frame").to_pylist()
    values = table.column("values").to_pylist()
    by_subject = {}
    for i, (s, f) in enumerate(zip(subjects, frames)):
        by_subject.setdefault(s, {})[f] = i
    out = []
    for s, f, v in zip(subjects, frames, values):
        rows = [by_subject[s][g] for g in range(f - radius, f + radius + 1) if g in by_subject[s]]
        n = len(rows)
        out.append([sum(values[r][k] for r in rows) / n for k in range(len(v))])
    result = table.set_column(
        table.schema.get_field_index("values"),
        table.schema.field("values"),
        pa.array(out, type=table.schema.field("values").type),
    )
    sink = sys.stdout.buffer
    with ipc.new_stream(sink, result.schema) as w:
        w.write_table(result)


if __name__ == "__main__":
    main()
