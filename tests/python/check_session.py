#!/usr/bin/env python3
"""Decode every message of an MCAP file with the official Python client and print a summary.

Usage: check_session.py FILE.mcap [FROM_NS TO_NS]

Uses `mcap` (indexed/seeking reader) and `mcap-protobuf-support` (protobuf decoding from
the schema data kneelog embeds). Prints ONE JSON object on stdout:

  {"library": str, "profile": str, "message_count": N,
   "schemas": [names], "metadata": {name: {k: v}}, "attachments": [{name, media_type, size}],
   "topics": {topic: {"schema": name, "count": N, "first_log_time": ns, "last_log_time": ns,
                      "first": {...}, "last": {...}}},
   "window": {topic: N}}   (with FROM_NS TO_NS: messages per topic with FROM <= log time
                            <= TO, read with the reader's time-window seek)

Messages are converted to plain JSON generically from their descriptors: every field by name,
google.protobuf.Timestamp as integer nanoseconds, unset fields with presence as null, enums
as numbers, non-finite floats as the strings "NaN", "inf", "-inf". The Rust test
(tests/python_client.rs) converts the same messages the same way and compares.
"""

import json
import math
import sys

from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory


def plain(msg):
    desc = msg.DESCRIPTOR
    if desc.full_name == "google.protobuf.Timestamp":
        return msg.seconds * 1_000_000_000 + msg.nanos
    out = {}
    for f in desc.fields:
        repeated = f.is_repeated if hasattr(f, "is_repeated") else f.label == f.LABEL_REPEATED
        if not repeated and f.has_presence and not msg.HasField(f.name):
            out[f.name] = None
            continue
        v = getattr(msg, f.name)
        if repeated:
            out[f.name] = [value(f, x) for x in v]
        else:
            out[f.name] = value(f, v)
    return out


def value(f, v):
    if f.message_type is not None:
        return plain(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "NaN"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return v
    if isinstance(v, bytes):
        return list(v)
    return v


def window_counts(path, start, end):
    counts = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        for _, channel, _ in reader.iter_messages(starting_at=start, ending_at=end):
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
    return counts


def main(path, window=None):
    topics = {}
    total = 0
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        header = reader.get_header()
        summary = reader.get_summary()
        for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=True):
            total += 1
            t = topics.get(channel.topic)
            p = plain(decoded)
            if t is None:
                t = topics[channel.topic] = {
                    "schema": schema.name if schema is not None else None,
                    "count": 0,
                    "first_log_time": message.log_time,
                    "first": p,
                }
            t["count"] += 1
            t["last_log_time"] = message.log_time
            t["last"] = p
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        attachments = [
            {"name": a.name, "media_type": a.media_type, "size": len(a.data)}
            for a in reader.iter_attachments()
        ]
    out = {
        "library": header.library,
        "profile": header.profile,
        "message_count": total,
        "summary_message_count": summary.statistics.message_count if summary and summary.statistics else None,
        "schemas": sorted(s.name for s in summary.schemas.values()) if summary else [],
        "metadata": metadata,
        "attachments": attachments,
        "topics": topics,
    }
    if window is not None:
        out["window"] = window_counts(path, *window)
    json.dump(out, sys.stdout, sort_keys=True, allow_nan=False)
    sys.stdout.write("\n")


if __name__ == "__main__":
    if len(sys.argv) not in (2, 4):
        sys.exit("usage: check_session.py FILE.mcap [FROM_NS TO_NS]")
    main(sys.argv[1], (int(sys.argv[2]), int(sys.argv[3])) if len(sys.argv) == 4 else None)
