"""The same work as xslider's `ingest`, `sync`, `label-translation` and `segmentation` stages,
with Python polars (and numpy for the interpolation and labels), for the comparison in `cargo bench -p xslider-tests --bench data`
(docs/benchmarks.md), which runs it on the same session file.

usage: python ingest_sync.py SESSION.jsonl[.zst] OUT_DIR

Reads the session's JSON lines, splits the topics, sorts each stream by device time and drops
repeated time stamps, converts to SI, writes one Parquet file per stream, then resamples every
IMU channel and the SLAM pose (heading unwrapped) onto a 70 Hz grid, masking gaps, and writes
the synced table; then the labels (centre of mass, IMU positions, Cartesian and Polar steps) and
the segmentation (20 s sequences, a hashed split by blocks of 10, training statistics, the long
train and test tables). Prints the seconds each stage took as JSON.
"""
import hashlib
import io
import json
import math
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

# Label translation: the anchor to the centre of mass, each IMU placed by its offset, per-step
# Cartesian and Polar labels (the Polar course is a recursion, so a loop over each valid stretch).
manifest_path = session.removesuffix(".zst").removesuffix(".jsonl") + ".manifest.json"
with open(manifest_path) as f:
    manifest = json.load(f)
anchor = manifest["slam_anchor"]
phi = columns["slam_heading_rad"]
sin, cos = np.sin(phi), np.cos(phi)
com_x = columns["slam_x_m"] - (cos * anchor["x_m"] - sin * anchor["y_m"])
com_y = columns["slam_y_m"] - (sin * anchor["x_m"] + cos * anchor["y_m"])
step_valid = np.zeros(len(grid), dtype=bool)
step_valid[:-1] = valid[:-1] & valid[1:]
labels = {"t_ns": grid, "valid": step_valid, "com_x_m": com_x, "com_y_m": com_y, "heading_rad": phi}


def wrap(a):
    w = a - math.tau * math.floor((a + math.pi) / math.tau)
    return w + math.tau if w <= -math.pi else w


def polar(dx, dy, course):
    dd, dphi = np.empty(len(dx)), np.empty(len(dx))
    carry_x = carry_y = 0.0
    for k in range(len(dx)):
        ex, ey = dx[k] + carry_x, dy[k] + carry_y
        turn = 0.0
        if math.hypot(ex, ey) >= 1e-4:
            turn = wrap(math.atan2(ey, ex) - course)
            if turn > math.pi / 2:
                turn -= math.pi
            elif turn <= -math.pi / 2:
                turn += math.pi
        course = wrap(course + turn)
        c, s = math.cos(course), math.sin(course)
        along = ex * c + ey * s
        carry_x, carry_y = ex - along * c, ey - along * s
        dd[k], dphi[k] = along, turn
    return dd, dphi


edges = np.flatnonzero(np.diff(np.concatenate([[0], step_valid.astype(np.int8), [0]])))
for name in ["imu1", "imu2"]:
    m = manifest["imus"][name]
    r, bearing = np.hypot(m["x_m"], m["y_m"]), np.arctan2(m["y_m"], m["x_m"])
    px, py = com_x + r * np.cos(phi + bearing), com_y + r * np.sin(phi + bearing)
    dx = np.where(step_valid, np.append(np.diff(px), np.nan), np.nan)
    dy = np.where(step_valid, np.append(np.diff(py), np.nan), np.nan)
    dd, dphi = np.full(len(grid), np.nan), np.full(len(grid), np.nan)
    for a, b in zip(edges[::2], edges[1::2]):
        dd[a:b], dphi[a:b] = polar(dx[a:b].tolist(), dy[a:b].tolist(), float(phi[a]))
    labels.update({f"{name}_x_m": px, f"{name}_y_m": py, f"{name}_dx_m": dx, f"{name}_dy_m": dy, f"{name}_dd_m": dd, f"{name}_dphi_rad": dphi})
pl.DataFrame(labels).write_parquet(f"{out}/labels.parquet", compression="zstd", compression_level=3)
t3 = time.perf_counter()

# Segmentation: 20 s sequences in fully valid stretches, blocks of 10 split by a hash, training
# statistics, and the long train and test tables (float32 inputs).
channels = ["acc_x", "acc_y", "acc_z", "gyr_x", "gyr_y", "gyr_z", "mag_x", "mag_y", "mag_z"]
inputs = np.stack([columns[f"imu2_{c}"] for c in channels])
ok = valid & step_valid & np.isfinite(inputs).all(axis=0)
length = 20 * 70
edges = np.flatnonzero(np.diff(np.concatenate([[0], ok.astype(np.int8), [0]])))
starts = np.concatenate([np.arange(a, b - length + 1, length) for a, b in zip(edges[::2], edges[1::2])] or [np.zeros(0, np.int64)]).astype(np.int64)
block = np.arange(len(starts)) // 10
n_blocks = int(block[-1]) + 1 if len(starts) else 0
ranked = sorted(range(n_blocks), key=lambda b: hashlib.blake2b(f"{manifest['session_id']}\0{0}\0{b}".encode()).hexdigest())
test_block = np.zeros(n_blocks, dtype=bool)
test_block[ranked[: max(1, round(0.2 * n_blocks))]] = True
is_test = test_block[block]
train_rows = (starts[~is_test, None] + np.arange(length)).ravel()
mean, std = inputs[:, train_rows].mean(axis=1), np.maximum(inputs[:, train_rows].std(axis=1), 1e-9)
label_columns = {c: labels[f"imu2_{c}"] for c in ["dx_m", "dy_m", "dd_m", "dphi_rad", "x_m", "y_m"]}
label_columns["heading_rad"] = phi
label_columns["fusion_heading_rad"] = columns["fusion2_heading_rad"]
for split, chosen in [("train", ~is_test), ("test", is_test)]:
    ids = np.flatnonzero(chosen).astype(np.int32)
    rows = (starts[chosen, None] + np.arange(length)).ravel()
    table = {"sequence": np.repeat(ids, length), "k": np.tile(np.arange(length, dtype=np.int32), len(ids)), "t_ns": grid[rows]}
    table.update({c: inputs[i, rows].astype(np.float32) for i, c in enumerate(channels)})
    table.update({c: v[rows] for c, v in label_columns.items()})
    pl.DataFrame(table).write_parquet(f"{out}/{split}.parquet", compression="zstd", compression_level=3)
pl.DataFrame({"sequence": np.arange(len(starts), dtype=np.int32), "split": np.where(is_test, "test", "train"), "block": block.astype(np.int32), "start_ns": grid[starts]}).write_parquet(f"{out}/sequences.parquet", compression="zstd", compression_level=3)
with open(f"{out}/normalisation.json", "w") as f:
    json.dump({"channels": channels, "mean": mean.tolist(), "std": std.tolist(), "n_samples": len(train_rows)}, f)
t4 = time.perf_counter()
print(json.dumps({"ingest_s": t1 - t0, "sync_s": t2 - t1, "label_s": t3 - t2, "segment_s": t4 - t3, "messages": frame.height, "grid": len(grid)}))
