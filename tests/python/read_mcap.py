#!/usr/bin/env python3
"""Decodes an MCAP recording with the reference Python stack and prints it as JSON.

Usage: read_mcap.py [--summary] FILE.mcap

Uses `mcap.reader.make_reader` (CRCs validated) with `mcap_protobuf.decoder.DecoderFactory`, so
every message is decoded from the protobuf schema stored in the file itself, independently of the
Rust code that wrote it. The Rust interoperability test (tests/tests/python_interop.rs) compares the
output field by field with what it wrote.
"""

import json
import struct
import sys

from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

# foxglove.PackedElementField.NumericType -> struct format (little-endian).
NUMERIC_FORMATS = {
    1: "<B",  # UINT8
    2: "<b",  # INT8
    3: "<H",  # UINT16
    4: "<h",  # INT16
    5: "<I",  # UINT32
    6: "<i",  # INT32
    7: "<f",  # FLOAT32
    8: "<d",  # FLOAT64
}


def timestamp(ts):
    return {"seconds": ts.seconds, "nanos": ts.nanos}


def pose(p):
    return {
        "position": [p.position.x, p.position.y, p.position.z],
        "orientation": [p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w],
    }


def packed_fields(fields):
    return [{"name": f.name, "offset": f.offset, "type": f.type} for f in fields]


def unpack(data, base, field):
    return struct.unpack_from(NUMERIC_FORMATS[field.type], data, base + field.offset)[0]


def grid(m):
    rows = len(m.data) // m.row_stride if m.row_stride else 0
    cells = [
        [
            {f.name: unpack(m.data, r * m.row_stride + c * m.cell_stride, f) for f in m.fields}
            for c in range(m.column_count)
        ]
        for r in range(rows)
    ]
    return {
        "timestamp": timestamp(m.timestamp),
        "frame_id": m.frame_id,
        "pose": pose(m.pose),
        "column_count": m.column_count,
        "cell_size": [m.cell_size.x, m.cell_size.y],
        "row_stride": m.row_stride,
        "cell_stride": m.cell_stride,
        "fields": packed_fields(m.fields),
        "data_hex": m.data.hex(),
        "rows": rows,
        "cells": cells,
    }


def point_cloud(m):
    count = len(m.data) // m.point_stride if m.point_stride else 0
    points = [
        {f.name: unpack(m.data, i * m.point_stride, f) for f in m.fields} for i in range(count)
    ]
    return {
        "timestamp": timestamp(m.timestamp),
        "frame_id": m.frame_id,
        "pose": pose(m.pose),
        "point_stride": m.point_stride,
        "fields": packed_fields(m.fields),
        "point_count": count,
        "points": points,
    }


def map_set(m):
    which = m.source.WhichOneof("kind")
    source = {"kind": which}
    if which == "roadrunner":
        s = m.source.roadrunner
        source.update(
            model_version=s.model_version, artifact_sha256=s.artifact_sha256, shadow=s.shadow
        )
    elif which == "xracer":
        source.update(stack=m.source.xracer.stack, version=m.source.xracer.version)
    elif which == "sim_truth":
        source.update(world=m.source.sim_truth.world)
    elif which == "hindsight":
        h = m.source.hindsight
        source.update(maps_fused=h.maps_fused, label_version=h.label_version)
    return {
        "timestamp": timestamp(m.timestamp),
        "frame_id": m.frame_id,
        "vehicle_id": m.vehicle_id,
        "frame_kind": m.frame_kind,
        "center": {"x": m.center.x, "y": m.center.y, "z": m.center.z, "yaw": m.center.yaw},
        "has_center": m.HasField("center"),
        "resolution": m.resolution,
        "rows": m.rows,
        "cols": m.cols,
        "layers": [
            {
                "name": layer.name,
                "encoding": layer.encoding,
                "scale": layer.scale,
                "offset": layer.offset,
                "data_hex": layer.data.hex(),
                "kind": layer.kind,
            }
            for layer in m.layers
        ],
        "source": source,
        "sequence": m.sequence,
    }


DECODED = {
    "foxglove.Grid": grid,
    "foxglove.PointCloud": point_cloud,
    "roadrunner.v1.MapSet": map_set,
}


def summarize(path):
    """Decodes every message but prints only per-topic counts, a few fields and the metadata."""
    topics = {}
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory()])
        metadata = [{"name": m.name, "entries": dict(m.metadata)} for m in reader.iter_metadata()]
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            t = topics.setdefault(channel.topic, {"schema": schema.name, "count": 0})
            t["count"] += 1
            if schema.name == "foxglove.CompressedImage":
                t["format"] = decoded.format
                t["frame_id"] = decoded.frame_id
                t["bytes"] = len(decoded.data)
            elif schema.name == "foxglove.PointCloud":
                t["fields"] = [f.name for f in decoded.fields]
                t["points"] = len(decoded.data) // decoded.point_stride if decoded.point_stride else 0
            elif schema.name == "foxglove.CameraCalibration":
                t["K"] = list(decoded.K)
                t["width"] = decoded.width
    json.dump({"topics": topics, "metadata": metadata}, sys.stdout, allow_nan=False)
    sys.stdout.write("\n")


def main(path):
    out = {"messages": []}
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory()])
        header = reader.get_header()
        out["header"] = {"profile": header.profile, "library": header.library}
        summary = reader.get_summary()
        stats = summary.statistics
        out["summary"] = {
            "message_count": stats.message_count,
            "chunk_count": stats.chunk_count,
            "start": stats.message_start_time,
            "end": stats.message_end_time,
            "channels": sorted(
                [
                    {
                        "topic": c.topic,
                        "message_encoding": c.message_encoding,
                        "schema": summary.schemas[c.schema_id].name,
                        "schema_encoding": summary.schemas[c.schema_id].encoding,
                    }
                    for c in summary.channels.values()
                ],
                key=lambda c: c["topic"],
            ),
        }
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            extract = DECODED.get(schema.name)
            out["messages"].append(
                {
                    "topic": channel.topic,
                    "schema": schema.name,
                    "log_time": message.log_time,
                    "publish_time": message.publish_time,
                    "sequence": message.sequence,
                    "decoded": extract(decoded) if extract else None,
                }
            )
    # allow_nan=False: NaN is not JSON, so fail loudly rather than emit something unparsable.
    json.dump(out, sys.stdout, allow_nan=False)
    sys.stdout.write("\n")


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--summary":
        summarize(sys.argv[2])
    elif len(sys.argv) == 2:
        main(sys.argv[1])
    else:
        sys.exit("usage: read_mcap.py [--summary] FILE.mcap")
