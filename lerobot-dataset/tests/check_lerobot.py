#!/usr/bin/env python3
"""Check that a LeRobot v3.0 dataset directory loads the way lerobot 0.6.1 loads it.

Usage: check_lerobot.py DATASET_ROOT

Without torch, this replays lerobot's read path step by step with pyarrow,
pandas and datasets (what `LeRobotDatasetMetadata` and `DatasetReader` do):
info.json, `datasets.Dataset.from_parquet` on data/*/*.parquet with the
features built from info.json (`get_hf_features_from_features`), the tasks
table through pandas (task string from the index), the episodes table and
stats.json. If `import lerobot` works, it also runs the real
`LeRobotDataset` check (notes section 4, generalised to any features).

Prints one line starting with "OK" and exits 0, or prints the failure to
stderr and exits 1.
"""

import glob
import json
import os
import sys
import tempfile
import traceback

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
if "HF_HOME" not in os.environ:
    os.environ["HF_HOME"] = tempfile.mkdtemp(prefix="check-lerobot-hf-")

STAT_KEYS = {"min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"}
DEFAULT_FEATURES = {
    "timestamp": "float32",
    "frame_index": "int64",
    "episode_index": "int64",
    "index": "int64",
    "task_index": "int64",
}


def load_info(root):
    with open(os.path.join(root, "meta", "info.json")) as f:
        info = json.load(f)
    # lerobot's load_info turns shapes into tuples.
    for ft in info["features"].values():
        ft["shape"] = tuple(ft["shape"])
    assert info["codebase_version"] == "v3.0", info["codebase_version"]
    assert isinstance(info["fps"], int) and info["fps"] > 0, info["fps"]
    assert info["total_tasks"] >= 1, "total_tasks must be >= 1"
    assert info["video_path"] is None or not any(
        ft["dtype"] == "video" for ft in info["features"].values()
    )
    for key, dtype in DEFAULT_FEATURES.items():
        ft = info["features"][key]
        assert ft["dtype"] == dtype and ft["shape"] == (1,), (key, ft)
    for key, ft in info["features"].items():
        assert "/" not in key, key
        if ft["dtype"] == "image":
            assert ft["names"] is not None and len(ft["names"]) == 3, (key, ft)
            assert ft["shape"][2] == 3, (key, ft["shape"])
    return info


def hf_features(features):
    """lerobot.datasets.feature_utils.get_hf_features_from_features."""
    import datasets

    out = {}
    for key, ft in features.items():
        if ft["dtype"] == "video":
            continue
        if ft["dtype"] == "image":
            out[key] = datasets.Image()
        elif ft["shape"] == (1,):
            out[key] = datasets.Value(dtype=ft["dtype"])
        elif len(ft["shape"]) == 1:
            out[key] = datasets.Sequence(length=ft["shape"][0], feature=datasets.Value(dtype=ft["dtype"]))
        else:
            raise AssertionError(f"unsupported feature shape {key}: {ft['shape']}")
    return datasets.Features(out)


def check_arrow_schema(root, info):
    import pyarrow as pa
    import pyarrow.parquet as pq

    files = sorted(glob.glob(os.path.join(root, "data", "*", "*.parquet")))
    assert files, "no data files"
    want = {k: ft for k, ft in info["features"].items() if ft["dtype"] != "video"}
    for path in files:
        schema = pq.read_schema(path)
        assert set(schema.names) == set(want), (path, schema.names)
        for key, ft in want.items():
            t = schema.field(key).type
            if ft["dtype"] == "image":
                assert t == pa.struct([("bytes", pa.binary()), ("path", pa.string())]), (key, t)
            elif ft["shape"] == (1,):
                assert t == pa.from_numpy_dtype(ft["dtype"]), (key, t)
            else:
                assert pa.types.is_fixed_size_list(t) and t.list_size == ft["shape"][0], (key, t)
                assert t.value_type == pa.float32(), (key, t)
    return files


def load_tasks(root):
    """lerobot.datasets.io_utils.load_tasks."""
    import pandas as pd
    import pyarrow.parquet as pq

    path = os.path.join(root, "meta", "tasks.parquet")
    assert pq.read_schema(path).pandas_metadata is not None, "tasks.parquet has no pandas metadata"
    tasks = pd.read_parquet(path)
    tasks.index.name = "task"
    assert list(tasks["task_index"]) == list(range(len(tasks))), list(tasks["task_index"])
    for i in range(len(tasks)):
        name = tasks.iloc[i].name
        assert isinstance(name, str) and name, f"task {i} comes back as {name!r} (pandas index lost?)"
    return tasks


def load_episodes(root, cache_dir):
    """lerobot.datasets.io_utils.load_episodes (stats/* columns dropped)."""
    import datasets

    paths = sorted(glob.glob(os.path.join(root, "meta", "episodes", "*", "*.parquet")))
    assert paths, "no episodes parquet"
    eps = datasets.Dataset.from_parquet(paths, cache_dir=cache_dir)
    eps = eps.select_columns([c for c in eps.column_names if not c.startswith("stats/")])
    required = {
        "episode_index", "tasks", "length", "data/chunk_index", "data/file_index",
        "dataset_from_index", "dataset_to_index", "meta/episodes/chunk_index", "meta/episodes/file_index",
    }
    assert required <= set(eps.column_names), sorted(required - set(eps.column_names))
    return eps


def to_chw(img):
    """What hf_transform_to_torch + ToTensor give for an image: float32 CHW in [0, 1]."""
    import numpy as np

    arr = np.asarray(img.convert("RGB") if img.mode != "RGB" else img, dtype=np.float32) / 255.0
    return arr.transpose(2, 0, 1)


def check_stats(root, info):
    import numpy as np

    path = os.path.join(root, "meta", "stats.json")
    with open(path) as f:
        stats = json.load(f)
    for key, ft in info["features"].items():
        assert key in stats, f"no stats for {key}"
        s = {k: np.array(v) for k, v in stats[key].items()}
        assert STAT_KEYS <= set(s), (key, sorted(set(s)))
        want = (3, 1, 1) if ft["dtype"] in ("image", "video") else tuple(ft["shape"])
        for k in STAT_KEYS - {"count"}:
            assert s[k].shape == want, (key, k, s[k].shape, want)
            assert np.isfinite(s[k]).all(), (key, k)
        assert s["count"].shape == (1,), (key, s["count"].shape)
        assert (s["min"] <= s["max"]).all(), key
    return stats


def check_stat_values(stats, info, ds, max_image_samples=50_000_000):
    """Recomputes stats.json from the data with numpy (default linear quantiles).

    Vectors and the standard columns always; images (per channel over all
    pixels, /255) only while the pixel count stays under `max_image_samples`.
    """
    import numpy as np

    n = len(ds)
    qs = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}
    for key, ft in info["features"].items():
        s = {k: np.array(v, dtype=np.float64) for k, v in stats[key].items()}
        if ft["dtype"] == "image":
            h, w = ft["shape"][0], ft["shape"][1]
            if n * h * w > max_image_samples:
                continue
            counts = np.zeros((3, 256), dtype=np.int64)
            for i in range(n):
                px = np.asarray(ds[i][key].convert("RGB"), dtype=np.uint8).reshape(-1, 3)
                for c in range(3):
                    counts[c] += np.bincount(px[:, c], minlength=256)
            per_channel = [np.repeat(np.arange(256) / 255.0, counts[c]) for c in range(3)]
            want = {
                "min": [v.min() for v in per_channel],
                "max": [v.max() for v in per_channel],
                "mean": [v.mean() for v in per_channel],
                "std": [v.std() for v in per_channel],
                **{k: [np.quantile(v, q) for v in per_channel] for k, q in qs.items()},
            }
            want = {k: np.array(v).reshape(3, 1, 1) for k, v in want.items()}
        else:
            col = np.asarray(ds.with_format("numpy")[key], dtype=np.float64).reshape(n, -1)
            want = {
                "min": col.min(axis=0),
                "max": col.max(axis=0),
                "mean": col.mean(axis=0),
                "std": col.std(axis=0),
                **{k: np.quantile(col, q, axis=0) for k, q in qs.items()},
            }
        for k, v in want.items():
            assert np.allclose(s[k], v, rtol=1e-9, atol=1e-12), (key, k, s[k], v)
        assert int(s["count"][0]) == n, (key, s["count"])


def check_read_path(root):
    import datasets
    import numpy as np

    info = load_info(root)
    files = check_arrow_schema(root, info)
    tasks = load_tasks(root)
    cache_dir = os.path.join(os.environ["HF_HOME"], "check-lerobot-cache")
    eps = load_episodes(root, cache_dir)
    assert len(eps) == info["total_episodes"], (len(eps), info["total_episodes"])

    feats = hf_features(info["features"])
    ds = datasets.Dataset.from_parquet(files, features=feats, cache_dir=cache_dir)
    n = info["total_frames"]
    assert len(ds) == n, (len(ds), n)
    index = ds["index"]
    assert list(index) == list(range(n)), "index is not 0..F-1 in file order"
    ep_index = list(ds["episode_index"])
    assert sorted(set(ep_index)) == list(range(info["total_episodes"])), "episodes missing"

    for e in range(len(eps)):
        row = eps[e]
        assert row["episode_index"] == e, row
        lo, hi = row["dataset_from_index"], row["dataset_to_index"]
        assert hi - lo == row["length"] > 0, row
        assert ep_index[lo:hi] == [e] * (hi - lo), f"episode {e} rows are not {lo}..{hi}"
        assert lo == 0 or ep_index[lo - 1] != e
        task_names = {tasks.iloc[t].name for t in set(ds[lo:hi]["task_index"])}
        assert task_names <= set(row["tasks"]), (e, task_names, row["tasks"])

    cameras = [k for k, ft in info["features"].items() if ft["dtype"] == "image"]
    for idx in sorted({0, n // 2, n - 1}):
        item = ds[idx]
        for key, ft in info["features"].items():
            v = item[key]
            if ft["dtype"] == "image":
                chw = to_chw(v)
                h, w = ft["shape"][0], ft["shape"][1]
                assert chw.shape == (3, h, w), (key, chw.shape)
                assert 0.0 <= chw.min() and chw.max() <= 1.0, key
            elif ft["shape"] == (1,):
                assert np.isscalar(v) or np.asarray(v).shape == (), (key, v)
            else:
                arr = np.asarray(v, dtype=np.float32)
                assert arr.shape == tuple(ft["shape"]) and np.isfinite(arr).all(), (key, arr.shape)
        task = tasks.iloc[item["task_index"]].name
        assert isinstance(task, str) and task, task
        assert abs(item["timestamp"] - item["frame_index"] / info["fps"]) < 1e-4, item["timestamp"]
    assert int(ds[n - 1]["index"]) == n - 1

    stats = check_stats(root, info)
    check_stat_values(stats, info, ds)
    return info, cameras


def check_lerobot(root, info):
    """The LeRobotDataset snippet of the notes, section 4, for any features."""
    import torch
    from lerobot.datasets import CODEBASE_VERSION, LeRobotDataset

    fps = info["fps"]
    ds = LeRobotDataset("local/check", root=root)
    m = ds.meta
    assert CODEBASE_VERSION == "v3.0" and m.info.codebase_version == "v3.0" and m.fps == fps
    assert len(ds) == m.total_frames > 0 and ds.num_episodes == m.total_episodes
    it = ds[0]
    vectors = [k for k, ft in info["features"].items() if ft["dtype"] == "float32" and ft["shape"] != (1,)]
    for k in vectors:
        assert it[k].dtype == torch.float32 and tuple(it[k].shape) == tuple(info["features"][k]["shape"]), k
    for k in m.camera_keys:
        h, w = info["features"][k]["shape"][:2]
        assert tuple(it[k].shape) == (3, h, w) and 0.0 <= float(it[k].min()) and float(it[k].max()) <= 1.0, k
    assert isinstance(it["task"], str) and it["task"], it["task"]
    last = ds[len(ds) - 1]
    assert int(last["index"]) == len(ds) - 1
    for k in m.features:
        if k in m.stats:
            assert {"min", "max", "mean", "std", "count", "q01", "q99"} <= set(m.stats[k]), k
    for k in m.camera_keys:
        assert k in m.stats and m.stats[k]["mean"].shape == (3, 1, 1), k
    if vectors:
        key = "action" if "action" in vectors else vectors[0]
        dt = LeRobotDataset("local/check", root=root, delta_timestamps={key: [i / fps for i in range(10)]})
        assert tuple(dt[0][key].shape) == (10, *info["features"][key]["shape"]) and f"{key}_is_pad" in dt[0]
        b = next(iter(torch.utils.data.DataLoader(ds, batch_size=min(4, len(ds)), num_workers=0)))
        assert b[vectors[0]].shape[0] == min(4, len(ds))
    return len(ds), m.total_episodes


def main():
    if len(sys.argv) != 2:
        print(__doc__.strip().splitlines()[2], file=sys.stderr)
        return 2
    root = sys.argv[1]
    try:
        info, cameras = check_read_path(root)
        try:
            import lerobot  # noqa: F401

            have_lerobot = True
        except Exception as e:  # ImportError, or a broken install
            have_lerobot = False
            why = f"{type(e).__name__}: {e}".splitlines()[0]
        if have_lerobot:
            frames, episodes = check_lerobot(root, info)
            peer = f"LeRobotDataset OK ({frames} frames, {episodes} episodes)"
        else:
            peer = f"LeRobotDataset not run ({why})"
    except Exception:
        traceback.print_exc()
        print(f"FAIL {root}", file=sys.stderr)
        return 1
    print(
        f"OK {root}: {info['total_frames']} frames, {info['total_episodes']} episodes, "
        f"{info['total_tasks']} tasks, cameras {cameras}; read path (pyarrow+pandas+datasets) OK; {peer}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
