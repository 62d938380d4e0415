#!/usr/bin/env python3
"""A client outside the project: subscribes to a vehicle's compact map over Zenoh with the
eclipse-zenoh package, decodes each roadrunner.v1.MapSet with nothing but the project's
FileDescriptorSet (no generated code), and prints one JSON line per map.

    subscribe_map.py --listen tcp/127.0.0.1:PORT --key fleet/veh-1/xracer/map \
        --descriptors mapset.fds --count 3 --timeout 60

Prints "ready" once subscribed, so a test can start the publisher after it.
"""
import argparse
import json
import math
import struct
import sys
import time

import zenoh
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory


def load_mapset_class(path):
    fds = descriptor_pb2.FileDescriptorSet()
    with open(path, "rb") as f:
        fds.ParseFromString(f.read())
    pool = descriptor_pool.DescriptorPool()
    for file in fds.file:
        pool.Add(file)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName("roadrunner.v1.MapSet"))


def decode_layer(layer, cells, enum):
    """Values of one layer as floats, NaN where unknown (the encodings of map.proto)."""
    name = enum.values_by_number[layer.encoding].name
    if name == "LAYER_ENCODING_FLOAT32":
        return list(struct.unpack(f"<{cells}f", layer.data))
    if name == "LAYER_ENCODING_UINT8_SCALED":
        return [math.nan if r == 255 else r * layer.scale + layer.offset for r in layer.data]
    if name == "LAYER_ENCODING_INT16_SCALED":
        raw = struct.unpack(f"<{cells}h", layer.data)
        return [math.nan if r == -32768 else r * layer.scale + layer.offset for r in raw]
    raise ValueError(f"layer {layer.name}: unknown encoding {name}")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--listen", required=True)
    ap.add_argument("--key", required=True)
    ap.add_argument("--descriptors", required=True)
    ap.add_argument("--count", type=int, default=1)
    ap.add_argument("--timeout", type=float, default=60.0)
    args = ap.parse_args()

    MapSet = load_mapset_class(args.descriptors)
    enum = MapSet.DESCRIPTOR.fields_by_name["layers"].message_type.fields_by_name["encoding"].enum_type

    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("listen/endpoints", json.dumps([args.listen]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(conf)
    sub = session.declare_subscriber(args.key)
    print("ready", flush=True)

    deadline = time.monotonic() + args.timeout
    got = 0
    while got < args.count:
        if time.monotonic() > deadline:
            print(f"timeout: {got} of {args.count} maps within {args.timeout} s", file=sys.stderr)
            return 1
        sample = sub.try_recv()
        if sample is None:
            time.sleep(0.01)
            continue
        msg = MapSet()
        msg.ParseFromString(sample.payload.to_bytes())
        cells = msg.rows * msg.cols
        out = {
            "key": str(sample.key_expr),
            "encoding": str(sample.encoding),
            "bytes": len(sample.payload.to_bytes()),
            "vehicle_id": msg.vehicle_id,
            "sequence": msg.sequence,
            "rows": msg.rows,
            "cols": msg.cols,
            "resolution": msg.resolution,
            "layers": {},
        }
        for layer in msg.layers:
            values = decode_layer(layer, cells, enum)
            known = [v for v in values if not math.isnan(v)]
            out["layers"][layer.name] = {
                "encoding": enum.values_by_number[layer.encoding].name,
                "known": len(known),
                "sum": sum(known),
            }
        print(json.dumps(out), flush=True)
        got += 1
    session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
