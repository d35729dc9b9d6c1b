"""The same work as xslider's `ingest` + `sync` stages, with Python polars (and numpy for the
interpolation), for the comparison in `cargo bench -p xslider-tests --bench data`
(docs/benchmarks.md), which runs it on the same session file.

usage: python ingest_sync.py SESSION.jsonl[.zst] OUT_DIR

Reads the session's JSON lines, splits the topics, sorts each stream by device time and drops
repeated time stamps, converts to SI, writes one Parquet file per stream, then resamples every
IMU channel and the SLAM pose (heading unwrapped) onto a 70 Hz grid, masking gaps, and writes
the synced table. Prints the seconds each half took as JSON.
"""
import io
import json
import sys
import time

import numpy as np
import polars as pl

session, out = sys.argv[1], sys.argv[2]
t0 = time.perf_counter()
if session.endswith(".zst"):
    import zstandard

    with open(session, "rb") as f:
        data = zstandard.ZstdDecompressor().stream_reader(f).read()
else:
    with open(session, "rb") as f:
        data = f.read()
frame = pl.read_ndjson(io.BytesIO(data), infer_schema_length=100000)
deg = np.pi / 180.0
streams = {}
for topic, name in [("imu1", "imu1"), ("imu2", "imu2"), ("imu1/fusion", "fusion1"), ("imu2/fusion", "fusion2"), ("slam", "slam")]:
    part = frame.filter(pl.col("topic") == topic).unnest("payload").sort("t_ns").unique("t_ns", keep="first", maintain_order=True)
    if name.startswith("imu"):
        part = part.select(
            "t_ns", "recv_ns",
            *[pl.col("acc").list.get(i).alias(f"acc_{a}") for i, a in enumerate("xyz")],
            *[(pl.col("gyr").list.get(i) * deg).alias(f"gyr_{a}") for i, a in enumerate("xyz")],
            *[pl.col("mag").list.get(i).alias(f"mag_{a}") for i, a in enumerate("xyz")],
        )
    elif name.startswith("fusion"):
        part = part.select(
            "t_ns", "recv_ns", (pl.col("heading") * deg).alias("heading_rad"),
            *[pl.col("lin_acc").list.get(i).alias(f"lin_acc_{a}") for i, a in enumerate("xyz")],
            *[pl.col("gravity").list.get(i).alias(f"gravity_{a}") for i, a in enumerate("xyz")],
        )
    else:
        part = part.select("t_ns", "recv_ns", pl.col("x").alias("x_m"), pl.col("y").alias("y_m"), (pl.col("heading") * deg).alias("heading_rad"))
    part.write_parquet(f"{out}/{name}.parquet", compression="zstd", compression_level=3)
    streams[name] = part
t1 = time.perf_counter()

start = max(streams["imu1"]["t_ns"][0], streams["imu2"]["t_ns"][0], streams["slam"]["t_ns"][0])
end = min(streams["imu1"]["t_ns"][-1], streams["imu2"]["t_ns"][-1], streams["slam"]["t_ns"][-1])
grid = start + np.round(np.arange(0, (end - start) / 1e9 * 70 + 1) * (1e9 / 70)).astype(np.int64)
columns = {"t_ns": grid}
valid = np.ones(len(grid), dtype=bool)


def resample(t, v, gap_ns):
    t = np.asarray(t)
    out = np.interp(grid, t, v)
    j = np.searchsorted(t, grid, side="right")
    lo = np.clip(j - 1, 0, len(t) - 1)
    hi = np.clip(j, 0, len(t) - 1)
    ok = (j > 0) & ((j < len(t)) | (grid == t[-1])) & ((t[hi] - t[lo]) <= gap_ns)
    return np.where(ok, out, np.nan), ok


for name in ["imu1", "imu2"]:
    s = streams[name]
    t = s["t_ns"].to_numpy()
    for c in s.columns[2:]:
        v, ok = resample(t, s[c].to_numpy(), 100_000_000)
        columns[f"{name}_{c}"] = v
        if not c.startswith("mag"):
            valid &= ok
for name in ["fusion1", "fusion2"]:
    s = streams[name]
    t = s["t_ns"].to_numpy()
    for c in s.columns[2:]:
        v = s[c].to_numpy()
        if c == "heading_rad":
            v = np.unwrap(v)
        r, _ = resample(t, v, 500_000_000)
        columns[f"{name}_{c}"] = (r + np.pi) % (2 * np.pi) - np.pi if c == "heading_rad" else r
s = streams["slam"]
t = s["t_ns"].to_numpy()
for c in ["x_m", "y_m", "heading_rad"]:
    v = s[c].to_numpy()
    if c == "heading_rad":
        v = np.unwrap(v)
    r, ok = resample(t, v, 500_000_000)
    valid &= ok
    columns[f"slam_{c}"] = (r + np.pi) % (2 * np.pi) - np.pi if c == "heading_rad" else r
columns["valid"] = valid
pl.DataFrame(columns).write_parquet(f"{out}/synced.parquet", compression="zstd", compression_level=3)
t2 = time.perf_counter()
print(json.dumps({"ingest_s": t1 - t0, "sync_s": t2 - t1, "messages": frame.height, "grid": len(grid)}))
