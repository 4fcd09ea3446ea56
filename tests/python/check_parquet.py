"""Reads a `kneelog export --format parquet` file with pandas (pyarrow engine) and prints, as
one JSON object, what tests/python_client.rs compares with kneelog's own view of the session:
the columns and their dtypes, the row count, the frame times, a few columns' values and the
labels, and the file's key-value metadata.

Usage: check_parquet.py FILE.parquet
"""

import json
import math
import sys

import pandas as pd
import pyarrow.parquet as pq


def plain(v):
    """A JSON value: NaN and missing as None, numpy scalars as Python numbers."""
    if v is None or v is pd.NA:
        return None
    if isinstance(v, float) and math.isnan(v):
        return None
    if hasattr(v, "item"):
        v = v.item()
        if isinstance(v, float) and math.isnan(v):
            return None
    return v


def main():
    path = sys.argv[1]
    df = pd.read_parquet(path)
    meta = pq.ParquetFile(path).metadata.metadata or {}
    out = {
        "rows": len(df),
        "columns": list(df.columns),
        "dtypes": {c: str(t) for c, t in df.dtypes.items()},
        "t_ns": [int(t) for t in df["t_ns"]],
        "values": {
            c: [plain(v) for v in df[c]]
            for c in ["theta_hy_deg", "nis", "gated", "thigh_segment_qw", "event", "trial"]
            if c in df.columns
        },
        "metadata": {k.decode(): v.decode() for k, v in meta.items()},
    }
    json.dump(out, sys.stdout)


if __name__ == "__main__":
    main()
