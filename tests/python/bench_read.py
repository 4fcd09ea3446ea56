#!/usr/bin/env python3
"""The Python peer of `kneelog bench`: read every message of an MCAP file with the `mcap`
reader and decode it with `mcap-protobuf-support`, as a Python consumer of a kneelog session
would. Prints one JSON object: {"count", "decoded", "seconds", "mcap", "mcap_protobuf_support"}.

    tests/.venv/bin/python tests/python/bench_read.py FILE [--raw]

`--raw` iterates the messages without decoding them (the reader alone).
Versions are pinned in tests/python/requirements.txt.
"""

import json
import sys
import time
from importlib import metadata

from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory


def main() -> int:
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    raw = "--raw" in sys.argv[1:]
    if len(args) != 1:
        print(__doc__, file=sys.stderr)
        return 2
    path = args[0]
    count = 0
    decoded = 0
    start = time.perf_counter()
    with open(path, "rb") as f:
        if raw:
            reader = make_reader(f)
            for _schema, _channel, _message in reader.iter_messages(log_time_order=True):
                count += 1
        else:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            for _s, _c, _m, msg in reader.iter_decoded_messages(log_time_order=True):
                count += 1
                if msg is not None:
                    decoded += 1
    seconds = time.perf_counter() - start
    print(
        json.dumps(
            {
                "count": count,
                "decoded": decoded,
                "seconds": seconds,
                "mcap": metadata.version("mcap"),
                "mcap_protobuf_support": metadata.version("mcap-protobuf-support"),
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
