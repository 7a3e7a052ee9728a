"""LeRobot datasets without lerobot: the v3.0 writer and the v3.0 / v2.1 reader, with pyarrow alone (lerobot does
not install beside this stack).

Written (v3.0): meta/info.json, meta/tasks.parquet (indexed by the task string, as pandas writes it),
meta/episodes/chunk-000/file-000.parquet (with each episode's stats), meta/stats.json (every feature's, cameras
included, with lerobot's quantiles) and data/chunk-000/file-000.parquet with camera frames as PNG bytes in
{bytes, path} structs, as HuggingFaceVLA/libero stores them. Read: those, v3.0 datasets whose cameras
are MP4 videos (decoded with PyAV at from_timestamp + timestamp, as lerobot does), v2.1 datasets (one parquet per
episode, meta/episodes.jsonl, meta/tasks.jsonl) and hub ids. The feature keys are LIBERO's.

    python -m xsvla.lerobot inspect demos/tabletop      # also a hub id, e.g. HuggingFaceVLA/libero
    python -m xsvla.lerobot standin demos/libero_standin  # the LIBERO schema with made-up content (offline checks)
"""
from __future__ import annotations

import argparse
import io
import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
from PIL import Image

LIBERO_IMAGE_KEYS = ("observation.images.image", "observation.images.image2")  # agentview, wrist
LIBERO_IMAGE_SIZE = 256  # the LeRobot LIBERO dataset's PNG frames, 256 x 256 x 3 (SmolVLA's LIBERO configs declare so)
LIBERO_FPS = 10  # the rate the LeRobot conversions of LIBERO record (read only to seek in videos)
STATE_KEY = "observation.state"
ACTION_KEY = "action"
TARGET_CENTER_KEY = "annotation.target_center"  # (x, y) in [0, 1000] of the current sub-task's target
TARGET_VISIBLE_KEY = "annotation.target_visible"
FPS = 20
INDEX_KEYS = ("timestamp", "frame_index", "episode_index", "index", "task_index")
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"


class DatasetError(ValueError):
    """A dataset that cannot be used as asked; the message names the file and the feature."""


def encode_png(img: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(img)).save(buf, format="PNG", compress_level=6)
    return buf.getvalue()


def decode_image(data: bytes) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))


# ----------------------------------------------------------------------------- lerobot's statistics
# What lerobot v0.4.4's writer stores (src/lerobot/datasets/compute_stats.py: compute_episode_stats,
# get_feature_stats, RunningQuantileStats, sample_indices, auto_downsample_height_width, aggregate_feature_stats):
# per episode and feature (strings aside) min, max, mean, std, count and five quantiles; cameras per channel, on a
# subsample of frames, pixel / 255, shape (3, 1, 1), count = frames sampled; the dataset's stats aggregate them.
# We compute in float64 throughout (lerobot v0.4.4 squares uint8 pixels, which wraps; fixed upstream since).
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)  # DEFAULT_QUANTILES
QUANTILE_KEYS = tuple(f"q{round(q * 100):02d}" for q in QUANTILES)  # q01 q10 q50 q90 q99
QUANTILE_BINS = 5000  # RunningQuantileStats' histogram


def stats_frame_indices(n: int) -> np.ndarray:
    """The frames of an n-frame episode its camera stats are computed on (sample_indices): all of them below 100,
    else n^0.75 of them (at least 100, at most 10,000), evenly spaced."""
    k = n if n < 100 else max(100, min(int(n ** 0.75), 10_000))
    return np.round(np.linspace(0, n - 1, k)).astype(int)


def stats_downsample(frames: np.ndarray) -> np.ndarray:
    """(k, H, W, 3) frames strided as auto_downsample_height_width does: a longest side of 300 px or more to ~150."""
    side = max(frames.shape[1:3])
    return frames if side < 300 else frames[:, ::side // 150, ::side // 150]


def histogram_quantiles(values: np.ndarray, weights: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """(len(QUANTILES),) estimates from samples taking `values` with multiplicities `weights`, as RunningQuantileStats
    reads them after one batch: a QUANTILE_BINS-bin histogram over [lo - 1e-10, hi + 1e-10], linear inside the first
    bin whose cumulative count reaches q * n; that bin being the first, its lower edge."""
    edges = np.linspace(lo - 1e-10, hi + 1e-10, QUANTILE_BINS + 1)
    bins = np.clip(np.searchsorted(edges, values, side="right") - 1, 0, QUANTILE_BINS - 1)  # as np.histogram bins
    cum = np.cumsum(np.bincount(bins, weights, QUANTILE_BINS))
    target = np.asarray(QUANTILES) * cum[-1]
    i = np.searchsorted(cum, target)  # cum[i - 1] < target <= cum[i], so bin i is not empty
    before = np.where(i > 0, cum[i - 1], 0.0)
    inside = edges[i] + (target - before) / (cum[i] - before) * (edges[i + 1] - edges[i])
    return np.where(i == 0, edges[0], inside)


def numeric_stats(x: np.ndarray) -> dict:
    """One episode's stats of a numeric feature, x (T, D): per dim; a single frame gets its mean as every quantile
    (_compute_basic_stats)."""
    x = x.astype(np.float64)
    stats = {"min": x.min(0), "max": x.max(0), "mean": x.mean(0), "std": x.std(0), "count": np.array([len(x)])}
    q = (np.repeat(x[:1], len(QUANTILES), 0) if len(x) < 2 else
         np.stack([histogram_quantiles(c, np.ones(len(c)), c.min(), c.max()) for c in x.T], 1))  # (5, D)
    return {**stats, **dict(zip(QUANTILE_KEYS, q))}


def image_stats(frames: np.ndarray) -> dict:
    """One episode's stats of a camera from its sampled frames, uint8 (k, H, W, 3): per channel over every pixel,
    in [0, 1], shape (3, 1, 1); count k. Pixels are integers, so a 256-value histogram per channel holds them all."""
    px = stats_downsample(frames).reshape(-1, 3)
    hist = np.stack([np.bincount(px[:, c], minlength=256) for c in range(3)]).astype(np.float64)  # (3, 256)
    v, n = np.arange(256.0), hist.sum(1)
    mean = hist @ v / n
    lo, hi = (hist > 0).argmax(1), 255 - (hist[:, ::-1] > 0).argmax(1)
    stats = {"min": lo, "max": hi, "mean": mean, "std": np.sqrt(np.maximum(hist @ v ** 2 / n - mean ** 2, 0))}
    q = np.stack([histogram_quantiles(v, h, a, b) for h, a, b in zip(hist, lo, hi)], 1)  # (5, 3)
    stats.update(zip(QUANTILE_KEYS, q))
    return {**{k: np.reshape(s / 255.0, (3, 1, 1)) for k, s in stats.items()}, "count": np.array([len(frames)])}


def aggregate_stats(episodes: list[dict]) -> dict:
    """A dataset's stats from its episodes' (aggregate_feature_stats): counts summed, means count-weighted,
    variances pooled (each episode's variance plus its mean's squared offset), min of the mins, max of the maxes,
    quantiles count-weighted (lerobot v0.4.4's rule; later versions take the envelope: min below q50, max above)."""
    out = {}
    for key in episodes[0]:
        s = [e[key] for e in episodes]
        n = np.array([e["count"][0] for e in s], np.float64)
        w = (n / n.sum()).reshape(-1, *[1] * np.ndim(s[0]["mean"]))  # (E, 1...) broadcasts over the stat's shape
        stack = lambda name: np.stack([e[name] for e in s])
        mean = (w * stack("mean")).sum(0)
        var = (w * (stack("std") ** 2 + (stack("mean") - mean) ** 2)).sum(0)
        out[key] = {"min": stack("min").min(0), "max": stack("max").max(0), "mean": mean, "std": np.sqrt(var),
                    "count": np.array([int(n.sum())]), **{q: (w * stack(q)).sum(0) for q in QUANTILE_KEYS}}
    return out


# ----------------------------------------------------------------------------- writer
class DatasetWriter:
    """Streams episodes into one LeRobot v3.0 dataset (one row group per episode).

    add_episode(frames, task, camera_stats=None, **episode_columns): frames maps every non-index feature to an
    array with T rows (images: uint8 (T, H, W, 3) or a list of T PNG byte strings). Each episode's stats
    (lerobot's, above) go into its meta/episodes row as stats/<feature>/<stat>, as lerobot flattens them; a camera
    given as PNGs has its sampled frames decoded for them, unless camera_stats holds its image_stats() already
    (computed where the raw frames are: the recorder's workers)."""

    def __init__(self, root: str | Path, features: dict, fps: int = FPS, robot_type: str = "tabletop"):
        self.root, self.features, self.fps, self.robot_type = Path(root), features, fps, robot_type
        self.user_keys = [k for k in features if k not in INDEX_KEYS]
        self.image_keys = [k for k in self.user_keys if features[k]["dtype"] == "image"]
        self.tasks: dict[str, int] = {}
        self.episodes: list[dict] = []
        self.episode_stats: list[dict] = []  # per episode: feature -> lerobot's stats (numpy)
        self.num_frames = 0
        self.acc: dict[str, list] = {}  # key -> [count, sum, sumsq, min, max] (float64)
        self.schema = pa.schema([(k, self._arrow_type(k)) for k in self.user_keys + list(INDEX_KEYS)])
        (self.root / "data/chunk-000").mkdir(parents=True, exist_ok=True)
        no_compress = {k: "NONE" for k in self.image_keys}  # PNG bytes do not compress further
        comp = {k: no_compress.get(k, "SNAPPY") for k in self.schema.names}
        self.writer = pq.ParquetWriter(self.root / DATA_PATH.format(chunk_index=0, file_index=0),
                                       self.schema, compression=comp)

    def _arrow_type(self, key: str) -> pa.DataType:
        f = self.features[key]
        if f["dtype"] == "image":
            return pa.struct([("bytes", pa.binary()), ("path", pa.string())])
        base = {"float32": pa.float32(), "float64": pa.float64(), "int64": pa.int64(), "bool": pa.bool_()}[f["dtype"]]
        return base if list(f["shape"]) == [1] else pa.list_(base, int(np.prod(f["shape"])))

    def _column(self, key: str, value, n: int, stats: dict | None = None) -> tuple[pa.Array, dict]:
        """One episode's column of a feature and the episode's stats of it (a camera's may be given)."""
        f = self.features[key]
        if f["dtype"] == "image":
            pngs = value if isinstance(value, list) else [encode_png(im) for im in value]
            pick = stats_frame_indices(n)
            if stats is None:  # only the sampled frames are decoded
                stats = image_stats(np.stack([decode_image(pngs[i]) for i in pick]) if isinstance(value, list)
                                    else value[pick])
            elif int(stats["count"][0]) != len(pick):
                raise DatasetError(f"camera_stats['{key}'] counts {int(stats['count'][0])} frames; lerobot's sample "
                                   f"of this {n}-frame episode has {len(pick)} (stats_frame_indices)")
            return pa.StructArray.from_arrays([pa.array(pngs, pa.binary()), pa.nulls(n, pa.string())],
                                              names=["bytes", "path"]), stats
        arr = np.asarray(value).reshape(n, -1).astype(np.dtype(f["dtype"]))
        if arr.shape[1] != int(np.prod(f["shape"])):
            raise DatasetError(f"feature '{key}': episode rows have {arr.shape[1]} values, expected shape {f['shape']}")
        self._accumulate(key, arr)
        typ = self._arrow_type(key)
        if pa.types.is_fixed_size_list(typ):
            return pa.FixedSizeListArray.from_arrays(pa.array(arr.reshape(-1)), typ.list_size), numeric_stats(arr)
        return pa.array(arr[:, 0], typ), numeric_stats(arr)

    def _accumulate(self, key: str, arr: np.ndarray):
        a = arr.astype(np.float64)
        s = [len(a), a.sum(0), (a * a).sum(0), a.min(0), a.max(0)]
        if key not in self.acc:
            self.acc[key] = s
        else:
            c = self.acc[key]
            self.acc[key] = [c[0] + s[0], c[1] + s[1], c[2] + s[2], np.minimum(c[3], s[3]), np.maximum(c[4], s[4])]

    def add_episode(self, frames: dict, task: str, camera_stats: dict | None = None, **episode_columns) -> int:
        missing = [k for k in self.user_keys if k not in frames]
        if missing:
            raise DatasetError(f"episode is missing features {missing} (expected {self.user_keys})")
        n = len(frames[ACTION_KEY]) if ACTION_KEY in frames else len(frames[self.user_keys[0]])
        ep = len(self.episodes)
        task_index = self.tasks.setdefault(task, len(self.tasks))
        idx = {"timestamp": np.arange(n) / self.fps, "frame_index": np.arange(n),
               "episode_index": np.full(n, ep), "index": self.num_frames + np.arange(n),
               "task_index": np.full(n, task_index)}
        values = {**frames, **idx}
        given = camera_stats or {}
        cols, stats = zip(*(self._column(k, values[k], n, given.get(k)) for k in self.schema.names))
        self.writer.write_table(pa.Table.from_arrays(list(cols), schema=self.schema))
        self.episode_stats.append(dict(zip(self.schema.names, stats)))
        flat = {f"stats/{k}/{name}": v.tolist() for k, d in self.episode_stats[-1].items() for name, v in d.items()}
        self.episodes.append({"episode_index": ep, "tasks": [task], "length": n,
                              "data/chunk_index": 0, "data/file_index": 0,
                              "dataset_from_index": self.num_frames, "dataset_to_index": self.num_frames + n, **flat,
                              "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0, **episode_columns})
        self.num_frames += n
        return ep

    def close(self) -> Path:
        self.writer.close()
        meta = self.root / "meta"
        (meta / "episodes/chunk-000").mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_pylist(self.episodes), self.root / EPISODES_PATH)
        _write_tasks_parquet(meta / "tasks.parquet", list(self.tasks))
        agg = aggregate_stats(self.episode_stats) if self.episode_stats else {}
        stats = {}
        for k in agg:  # cameras: the episodes' aggregate; numeric features: exact over every frame, and the quantiles
            if k in self.image_keys:
                stats[k] = {name: v.tolist() for name, v in agg[k].items()}
                continue
            n, s, ss, lo, hi = self.acc[k]
            mean = s / n
            std = np.sqrt(np.maximum(ss / n - mean * mean, 0.0))
            stats[k] = {"mean": mean.tolist(), "std": std.tolist(), "min": lo.tolist(), "max": hi.tolist(),
                        "count": [int(n)], **{q: agg[k][q].tolist() for q in QUANTILE_KEYS}}
        (meta / "stats.json").write_text(json.dumps(stats, indent=2))
        info = {"codebase_version": "v3.0", "robot_type": self.robot_type,
                "total_episodes": len(self.episodes), "total_frames": self.num_frames,
                "total_tasks": len(self.tasks), "chunks_size": 1000, "data_files_size_in_mb": 100,
                "video_files_size_in_mb": 200, "fps": self.fps, "splits": {"train": f"0:{len(self.episodes)}"},
                "data_path": DATA_PATH, "video_path": None, "features": self.features}
        (meta / "info.json").write_text(json.dumps(info, indent=4))
        return self.root


def _write_tasks_parquet(path: Path, tasks: list[str]):
    """meta/tasks.parquet as pandas writes a DataFrame indexed by the task string."""
    col = lambda name, pt, nt: {"name": name, "field_name": name, "pandas_type": pt, "numpy_type": nt, "metadata": None}
    pandas_meta = {"index_columns": ["task"], "column_indexes": [{**col(None, "unicode", "object"),
                                                                  "metadata": {"encoding": "UTF-8"}}],
                   "columns": [col("task_index", "int64", "int64"), col("task", "unicode", "object")],
                   "creator": {"library": "pyarrow", "version": pa.__version__}, "pandas_version": "2.2.3"}
    table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()), "task": pa.array(tasks, pa.string())})
    pq.write_table(table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()}), path)


# ----------------------------------------------------------------------------- the LIBERO schema, locally
LIBERO_STANDIN_TASKS = (  # LIBERO-Spatial tasks 0-3, as LIBERO spells them (task.language)
    "pick up the black bowl between the plate and the ramekin and place it on the plate",
    "pick up the black bowl next to the ramekin and place it on the plate",
    "pick up the black bowl from table center and place it on the plate",
    "pick up the black bowl on the cookie box and place it on the plate")


def libero_features(size: int = LIBERO_IMAGE_SIZE) -> dict:
    """info.json features of the LeRobot LIBERO dataset (HuggingFaceVLA/libero, v3.0): two PNG cameras (H, W, 3),
    the 8-D state (eef position, axis-angle, two gripper joints), the 7-D action (OSC delta pose, gripper
    -1 open / +1 close) and the index columns. The names follow sim/libero_env.py's mapping; readers check keys,
    dtypes and shapes, not names."""
    img = {"dtype": "image", "shape": [size, size, 3], "names": ["height", "width", "channel"]}
    return {LIBERO_IMAGE_KEYS[0]: dict(img), LIBERO_IMAGE_KEYS[1]: dict(img),
            STATE_KEY: {"dtype": "float32", "shape": [8], "names": ["x", "y", "z", "axis_angle_x", "axis_angle_y",
                                                                  "axis_angle_z", "gripper_l", "gripper_r"]},
            ACTION_KEY: {"dtype": "float32", "shape": [7], "names": ["x", "y", "z", "roll", "pitch", "yaw", "gripper"]},
            **{k: {"dtype": "float32" if k == "timestamp" else "int64", "shape": [1], "names": None} for k in INDEX_KEYS}}


def write_libero_standin(root: str | Path, episodes: int = 5, frames: int = 60, size: int = LIBERO_IMAGE_SIZE,
                         seed: int = 0) -> Path:
    """A LeRobot v3.0 dataset in the LeRobot LIBERO dataset's schema (libero_features) with made-up content, for
    running the paper-scale scripts offline: a grey table with a red square (the "target") drifting across it, a
    smooth random state and action, LIBERO-Spatial instructions. It adds the two annotation columns of the recorded
    tabletop datasets (the square's center in [0, 1000], always visible) so that csd.py's oracle teacher can label
    it; the real dataset has none (its stage 1 takes `--teacher Qwen/Qwen3-VL-4B-Instruct`)."""
    rng = np.random.default_rng(seed)
    features = {**libero_features(size), TARGET_CENTER_KEY: {"dtype": "float32", "shape": [2], "names": ["x", "y"]},
                TARGET_VISIBLE_KEY: {"dtype": "bool", "shape": [1], "names": None}}
    writer = DatasetWriter(root, features, fps=LIBERO_FPS, robot_type="panda")
    half = max(size // 16, 2)
    for ep in range(episodes):
        start, end = rng.uniform(half, size - half, (2, 2))  # (x, y) of the square at the first and last frame
        xy = start + np.linspace(0, 1, frames)[:, None] * (end - start)  # (T, 2) px
        cams = np.full((2, frames, size, size, 3), 150, np.uint8)
        for t, (x, y) in enumerate(xy.astype(int)):
            cams[0, t, y - half:y + half, x - half:x + half] = (200, 30, 30)
            cams[1, t, size // 2:, :] = (90, 90, 90) if t % 2 else (100, 100, 100)  # the wrist view: a gripper band
        walk = lambda dim: np.cumsum(rng.normal(0, 0.02, (frames, dim)), 0).astype(np.float32)
        action = np.clip(walk(7), -1, 1)
        action[:, 6] = np.where(np.arange(frames) < frames // 2, -1.0, 1.0)  # open, then close
        writer.add_episode({LIBERO_IMAGE_KEYS[0]: cams[0], LIBERO_IMAGE_KEYS[1]: cams[1], STATE_KEY: walk(8),
                            ACTION_KEY: action, TARGET_CENTER_KEY: (xy * 1000 / size).astype(np.float32),
                            TARGET_VISIBLE_KEY: np.ones(frames, bool)}, LIBERO_STANDIN_TASKS[ep % len(LIBERO_STANDIN_TASKS)])
    out = writer.close()
    info = json.loads((out / "meta/info.json").read_text())
    info["stand_in"] = "made-up content in the LeRobot LIBERO dataset's schema (xsvla/lerobot.py write_libero_standin)"
    (out / "meta/info.json").write_text(json.dumps(info, indent=4))
    return out


# ----------------------------------------------------------------------------- reader
def resolve_dataset(root_or_repo_id: str | Path) -> Path:
    """A local folder, or a hub dataset id downloaded with huggingface_hub (cached)."""
    path = Path(root_or_repo_id).expanduser()
    if path.exists():
        return path
    repo = str(root_or_repo_id)
    if repo.count("/") != 1 or repo.startswith((".", "/")):
        raise DatasetError(f"dataset '{repo}' is not a local folder nor a hub id of the form 'org/name'")
    try:
        from huggingface_hub import snapshot_download
        return Path(snapshot_download(repo_id=repo, repo_type="dataset"))
    except Exception as e:  # offline, unknown repo, auth: one message, not the hub's traceback
        raise DatasetError(f"dataset '{repo}' is not a local folder and could not be fetched from the "
                           f"Hugging Face hub ({type(e).__name__}: {str(e).splitlines()[0][:200]})") from None


def read_parquet(path: Path) -> pa.Table:
    """A parquet table, or one DatasetError naming the file (missing, truncated, corrupt)."""
    if not path.exists():
        raise DatasetError(f"missing file {path}")
    try:
        return pq.read_table(path)
    except Exception as e:  # truncated / corrupt parquet
        raise DatasetError(f"cannot read {path}: not a valid parquet file ({str(e).splitlines()[0][:160]})") from None


def _read_jsonl(path: Path) -> list[dict]:
    try:
        return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    except (OSError, json.JSONDecodeError) as e:
        raise DatasetError(f"cannot read {path}: {e}") from None


def _to_numpy(col: pa.ChunkedArray | pa.Array) -> np.ndarray:
    arr = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    if pa.types.is_fixed_size_list(arr.type) or pa.types.is_list(arr.type) or pa.types.is_large_list(arr.type):
        flat = pc.list_flatten(arr).to_numpy(zero_copy_only=False)
        return flat.reshape(len(arr), -1)
    return arr.to_numpy(zero_copy_only=False)


class _Chunks:
    """Row access into an image column kept as arrow chunks (one binary array may not pass 2 GiB)."""

    def __init__(self, col: pa.ChunkedArray):
        self.chunks = [(c.field("bytes"), c.field("path")) for c in col.chunks]
        self.starts = np.cumsum([0] + [len(c) for c in col.chunks])

    def get(self, i: int) -> tuple[bytes | None, str | None]:
        c = int(np.searchsorted(self.starts, i, side="right")) - 1
        data, path = self.chunks[c]
        j = i - int(self.starts[c])
        return data[j].as_py(), path[j].as_py()


class LeRobotDataset:
    """Frames of a LeRobot v3.0 (or v2.1) dataset: columns in memory, images decoded per item."""

    def __init__(self, root_or_repo_id: str | Path, required_features: list[str] | None = None):
        self.root = resolve_dataset(root_or_repo_id)
        info_path = self.root / "meta/info.json"
        try:
            self.info = json.loads(info_path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise DatasetError(f"{info_path}: not a LeRobot dataset ({type(e).__name__}: {e})") from None
        self.version = str(self.info.get("codebase_version", "?"))
        self.fps = int(self.info.get("fps", FPS))
        self.features = self.info.get("features", {})
        for k in required_features or []:
            if k not in self.features:
                raise DatasetError(f"{info_path}: dataset has no feature '{k}' "
                                   f"(it has: {', '.join(sorted(self.features))})")
        self.image_keys = [k for k, f in self.features.items() if f.get("dtype") in ("image", "video")]
        self.video_keys = [k for k, f in self.features.items() if f.get("dtype") == "video"]
        if self.version.startswith("v3"):
            table = self._load_v3()
        elif self.version.startswith("v2"):
            table = self._load_v2()
        else:
            raise DatasetError(f"{info_path}: codebase_version '{self.version}' (expected v3.0 or v2.1)")
        self._finish(table)
        stats_path = self.root / "meta/stats.json"
        self.stats = json.loads(stats_path.read_text()) if stats_path.exists() else None

    # -- loading
    def _load_v3(self) -> pa.Table:
        tasks = read_parquet(self.root / "meta/tasks.parquet")
        name = "task" if "task" in tasks.column_names else "__index_level_0__"
        if name not in tasks.column_names:
            raise DatasetError(f"{self.root / 'meta/tasks.parquet'}: no task string column")
        order = np.argsort(_to_numpy(tasks["task_index"]))
        self.tasks = [tasks[name][int(i)].as_py() for i in order]
        ep_files = sorted((self.root / "meta/episodes").glob("chunk-*/file-*.parquet"))
        if not ep_files:
            raise DatasetError(f"{self.root / 'meta/episodes'}: no episode metadata files")
        tables = [read_parquet(f) for f in ep_files]  # without the per-episode stats, as lerobot's load_episodes
        tables = [t.select([c for c in t.column_names if not c.startswith("stats/")]) for t in tables]
        self.episodes = sorted((r for t in tables for r in t.to_pylist()), key=lambda r: r["episode_index"])
        files = sorted((self.root / "data").glob("chunk-*/file-*.parquet"))
        if not files:
            raise DatasetError(f"{self.root / 'data'}: no data parquet files")
        return self._concat(files)

    def _load_v2(self) -> pa.Table:
        self.tasks = [t["task"] for t in sorted(_read_jsonl(self.root / "meta/tasks.jsonl"), key=lambda t: t["task_index"])]
        self.episodes = sorted(_read_jsonl(self.root / "meta/episodes.jsonl"), key=lambda e: e["episode_index"])
        size, tmpl = int(self.info.get("chunks_size", 1000)), self.info["data_path"]
        for e in self.episodes:
            for k in self.video_keys:  # one video per episode, starting at 0
                e[f"videos/{k}/from_timestamp"] = 0.0
        files = [self.root / tmpl.format(episode_chunk=e["episode_index"] // size, episode_index=e["episode_index"])
                 for e in self.episodes]
        return self._concat(files)

    def _concat(self, files: list[Path]) -> pa.Table:
        tables = []
        for f in files:
            t = read_parquet(f)
            for k, feat in self.features.items():
                if feat.get("dtype") != "video" and k not in t.column_names:
                    raise DatasetError(f"{f}: column for feature '{k}' is missing (info.json declares it)")
            tables.append(t.select([k for k in self.features if k in t.column_names]))
        try:
            return pa.concat_tables(tables, promote_options="permissive")
        except pa.ArrowInvalid as e:
            raise DatasetError(f"{self.root / 'data'}: data files disagree on their schema ({e})") from None

    def _finish(self, table: pa.Table):
        if "index" in table.column_names:
            idx = _to_numpy(table["index"])
            if np.any(np.diff(idx) < 0):
                table = table.take(pa.array(np.argsort(idx, kind="stable")))
        self.num_frames = table.num_rows
        self._cols = {k: self._numpy_column(table, k) for k in table.column_names  # numeric columns, all in memory
                      if k not in self.image_keys and self.features.get(k, {}).get("dtype") != "string"}
        self._images = {k: _Chunks(table[k]) for k in self.image_keys if k not in self.video_keys}
        ep_col = self.column("episode_index")
        starts = np.concatenate([[0], np.flatnonzero(np.diff(ep_col)) + 1, [len(ep_col)]])
        found = {int(ep_col[a]): (int(a), int(b)) for a, b in zip(starts[:-1], starts[1:]) if b > a}
        for e in self.episodes:
            i = int(e["episode_index"])
            a, b = found.get(i, (0, 0))
            if b - a != int(e["length"]):
                raise DatasetError(f"{self.root / 'data'}: episode {i} has {b - a} frames in the data files "
                                   f"but its metadata says {e['length']}")
            e["from_index"], e["to_index"] = found[i]
        self.num_episodes = len(self.episodes)
        self._ep_pos = {int(e["episode_index"]): j for j, e in enumerate(self.episodes)}
        self._task_index = self.column("task_index")
        self._validate_shapes()

    def _validate_shapes(self):
        for k, f in self.features.items():
            shape = tuple(int(s) for s in f.get("shape", ()))
            for path in sorted({self._video_path(k, e) for e in self.episodes} if k in self.video_keys else []):
                if not path.exists():
                    raise DatasetError(f"missing video file {path} (feature '{k}')")
            if k in self.image_keys:
                if self.num_frames == 0:
                    continue
                got = self.image(k, 0).shape
                if shape and got != shape and (got[2],) + got[:2] != shape:
                    raise DatasetError(f"{self._where(k)}: feature '{k}' frames are {got}, info.json says {shape}")
            elif k in self._cols:
                col = self.column(k)
                got = col.shape[1:] if col.ndim > 1 else (1,)
                if int(np.prod(got)) != int(np.prod(shape or (1,))):
                    raise DatasetError(f"{self._where(k)}: feature '{k}' has shape {got}, info.json says {list(shape)}")

    def _where(self, key: str) -> str:
        if key in self.video_keys:
            return str(self._video_path(key, self.episodes[0]))
        return str(self.root / "data")

    # -- access
    def __len__(self) -> int:
        return self.num_frames

    def _numpy_column(self, table: pa.Table, key: str) -> np.ndarray:
        arr = _to_numpy(table[key])
        shape = self.features.get(key, {}).get("shape")
        if arr.ndim > 1 and shape and int(np.prod(shape)) == arr.shape[1]:
            arr = arr.reshape((len(arr), *shape))
        return arr

    def dim(self, key: str) -> int:
        """Values per frame of a feature (its shape's product; 1 for a scalar)."""
        return int(np.prod(self.features[key].get("shape") or [1]))

    def column(self, key: str) -> np.ndarray:
        """A whole non-image column as numpy: (N,) for scalar features, (N, *shape) otherwise."""
        if key not in self._cols:
            raise DatasetError(f"{self.root}: no numeric column '{key}' (have: {', '.join(sorted(self._cols))})")
        return self._cols[key]

    def image(self, key: str, i: int) -> np.ndarray:
        """Decode one frame's camera image: uint8 (H, W, 3)."""
        if key in self.video_keys:
            ep = self.episodes[self._episode_of(i)]
            ts = float(ep.get(f"videos/{key}/from_timestamp", 0.0)) + float(self.column("timestamp")[i])
            return decode_video_frame(self._video_path(key, ep), ts, self.fps)
        data, path = self._images[key].get(i)
        if data is None:
            if path is None:
                raise DatasetError(f"{self.root / 'data'}: frame {i} of '{key}' has neither bytes nor a path")
            data = (self.root / path).read_bytes()
        try:
            return decode_image(data)
        except Exception as e:
            raise DatasetError(f"{self.root / 'data'}: frame {i} of '{key}' is not a decodable image ({e})") from None

    def _episode_of(self, i: int) -> int:
        return self._ep_pos[int(self.column("episode_index")[i])]

    def _video_path(self, key: str, ep: dict) -> Path:
        tmpl = self.info.get("video_path") or VIDEO_PATH
        if self.version.startswith("v2"):
            chunk = int(ep["episode_index"]) // int(self.info.get("chunks_size", 1000))
            return self.root / tmpl.format(episode_chunk=chunk, video_key=key, episode_index=int(ep["episode_index"]))
        return self.root / tmpl.format(video_key=key, chunk_index=int(ep.get(f"videos/{key}/chunk_index", 0)),
                                       file_index=int(ep.get(f"videos/{key}/file_index", 0)))

    def __getitem__(self, i: int) -> dict:
        if not 0 <= i < self.num_frames:
            raise IndexError(f"frame {i} out of range [0, {self.num_frames})")
        item = {k: self.image(k, i) for k in self.image_keys}
        for k in self.features:
            if k in self._cols:
                item[k] = self.column(k)[i]
        item["task"] = self.tasks[int(self._task_index[i])]
        return item


def decode_video_frame(path: Path, ts: float, fps: int) -> np.ndarray:
    """The frame of an MP4 shown at time ts (seconds): uint8 (H, W, 3), decoded with PyAV."""
    import av
    if not path.exists():
        raise DatasetError(f"missing video file {path}")
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            container.seek(max(int(ts / stream.time_base) - 1, 0), stream=stream, backward=True)
            last = None
            for frame in container.decode(stream):
                if frame.time is not None and frame.time >= ts - 0.5 / fps:
                    return frame.to_ndarray(format="rgb24")
                last = frame
    except av.error.FFmpegError as e:
        raise DatasetError(f"cannot decode {path} at {ts:.3f}s: {e}") from None
    if last is None:
        raise DatasetError(f"{path}: no video frame at {ts:.3f}s")
    return last.to_ndarray(format="rgb24")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="cmd", required=True)
    sub.add_parser("inspect", help="print a dataset's summary").add_argument("dataset")
    standin = sub.add_parser("standin", help="write a dataset in the LeRobot LIBERO schema with made-up content")
    standin.add_argument("out")
    standin.add_argument("--episodes", type=int, default=5)
    standin.add_argument("--frames", type=int, default=60)
    args = parser.parse_args(argv)
    if args.cmd == "standin":
        if Path(args.out).exists():
            raise SystemExit(f"xsvla/lerobot.py: {args.out} exists; remove it or pick another folder")
        print(f"{write_libero_standin(args.out, args.episodes, args.frames)}: {args.episodes} episodes x {args.frames} "
              f"frames in the LeRobot LIBERO schema (stand-in content)")
        return
    try:
        ds = LeRobotDataset(args.dataset)
        styles = sorted({str(e.get("operator_style")) for e in ds.episodes if "operator_style" in e})
        print(json.dumps({"root": str(ds.root), "version": ds.version, "fps": ds.fps, "episodes": ds.num_episodes,
                          "frames": ds.num_frames, "tasks": len(ds.tasks), "operator_styles": styles,
                          "features": {k: f"{f['dtype']} {f.get('shape')}" for k, f in ds.features.items()}}, indent=1))
    except (DatasetError, ValueError) as e:
        raise SystemExit(f"xsvla/lerobot.py: {e}") from None


if __name__ == "__main__":
    main()
