"""The on-disk synthetic corpus: pairs pre-generated once so that training steps never wait for data.

Layout of a corpus folder:
  manifest.json      format, generator version, SyntheticConfig, first seed, count, shard size, shard list,
                     and the folder photographs used (`--photos`: name, size, SHA-1 of each)
  shard_00000.npz    uncompressed npz of `shard_size` pairs: left, right (n,H,W,3) uint8; disp (n,H,W) float16
                     (left-view px; float16 keeps 1/16 px below 128 px, 1/8 px above); occlusion (n,H,W) bool;
                     seeds (n,) int64. Pair j of shard i has seed first_seed + i·shard_size + j.
Shards are written to a temporary name and renamed, so a shard file is always complete; a rerun with the same
arguments skips finished shards (resumable). `CorpusDataset` memory-maps the shards (the npz members are
stored uncompressed, so each array is a plain region of the file) and reads single pairs without loading a
shard; the OS page cache keeps hot pairs in RAM.

CLI: python -m ivf.data.corpus --out DIR --count N --height H --width W --workers W

`--scenes` writes the pairs instead as scene folders in the shared layout (left.png, right.png, disp.npy), a
held-out synthetic set for `ivf eval --data DIR`: choose a first seed outside the training corpus's range.
Unlike the real scenes, it may be used to choose checkpoints and inference settings.
"""
from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import shutil
import struct
import sys
import time
import zipfile
from dataclasses import asdict, fields
from pathlib import Path

import numpy as np

from ivf import io
from ivf.data.realism import REAL, Realism
from ivf.data.synthetic import GENERATOR_VERSION, SyntheticConfig, generate
from ivf.data.textures import photo_records
from ivf.errors import UserError
from ivf.files import atomic_file

FORMAT = "ivf-synthetic-corpus"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
ARRAYS = ("left", "right", "disp", "occlusion", "seeds")


def shard_name(index: int) -> str:
    return f"shard_{index:05d}.npz"


def write_corpus(out: str | Path, count: int, config: SyntheticConfig = SyntheticConfig(), *, workers: int = 1,
                 shard_size: int = 256, first_seed: int = 0, progress: bool = True) -> Path:
    """Generate `count` pairs into `out` (created), resuming a previous run with the same arguments.

    Returns the manifest path. Raises UserError when `out` holds a corpus made with other arguments.
    """
    if count < 1 or shard_size < 1 or workers < 1 or first_seed < 0:
        raise UserError("count, shard size and workers must be >= 1 and the first seed >= 0")
    root = Path(out).expanduser()
    root.mkdir(parents=True, exist_ok=True)
    n_shards = (count + shard_size - 1) // shard_size
    manifest = {
        "format": FORMAT, "format_version": FORMAT_VERSION, "generator_version": GENERATOR_VERSION,
        "config": asdict(config), "photos": photo_records(config.photo_dirs), "first_seed": int(first_seed),
        "count": int(count), "shard_size": int(shard_size),
        "shards": [{"file": shard_name(i), "first_seed": first_seed + i * shard_size,
                    "count": min(shard_size, count - i * shard_size)} for i in range(n_shards)],
        "complete": False,
    }
    _check_compatible(root, manifest)
    _write_json(root / MANIFEST, manifest)
    todo = [(str(root), i, s["first_seed"], s["count"], asdict(config)) for i, s in enumerate(manifest["shards"])
            if not _shard_ok(root / s["file"], s["count"])]
    started = time.time()
    done = 0
    if todo:
        if workers == 1:
            results = map(_make_shard, todo)
            _report_loop(results, len(todo), n_shards, progress, started)
        else:
            # spawn, not fork: a forked child can inherit locks held by the parent's threads (torch, OpenCV)
            ctx = multiprocessing.get_context("spawn")
            with ctx.Pool(processes=min(workers, len(todo)), initializer=_init_worker) as pool:
                _report_loop(pool.imap_unordered(_make_shard, todo), len(todo), n_shards, progress, started)
        done = len(todo)
    manifest["complete"] = True
    manifest["generated_pairs_this_run"] = sum(t[3] for t in todo)
    _write_json(root / MANIFEST, manifest)
    if progress and done:
        secs = time.time() - started
        pairs = manifest["generated_pairs_this_run"]
        print(f"corpus: {pairs} pairs in {secs:.1f} s ({pairs / max(secs, 1e-9):.1f} pairs/s) → {root}",
              file=sys.stderr)
    return root / MANIFEST


def write_scenes(out: str | Path, count: int, config: SyntheticConfig = SyntheticConfig(), *,
                 first_seed: int = 0) -> list[Path]:
    """Write pairs with seeds first_seed .. first_seed+count-1 as `out/synth_<seed>/` scene folders.

    disp.npy is the left-view GT everywhere (occluded pixels included, as MiddEval3's GT); occlusion.png marks
    the left pixels not visible in the right view. A folder already holding all three files is kept (resumable).
    """
    if count < 1 or first_seed < 0:
        raise UserError("count must be >= 1 and the first seed >= 0")
    root = Path(out).expanduser()
    record = {"generator_version": GENERATOR_VERSION, "config": asdict(config),
              "photos": photo_records(config.photo_dirs)}
    old = root / "synthetic_scenes.json"
    if old.is_file() and changed_keys(_normalised(json.loads(old.read_text())), record, record):
        raise UserError(f"{root} holds synthetic scenes made with another generator version or config; "
                        f"choose another --out")
    folders = []
    for seed in range(first_seed, first_seed + count):
        d = root / f"synth_{seed:08d}"
        if not all((d / f).is_file() for f in ("left.png", "right.png", "disp.npy")):
            pair = generate(seed, config)
            tmp = d.with_name(f".{d.name}.tmp-{os.getpid()}")
            io.save_scene(tmp, io.Scene(name=d.name, left=pair.left, right=pair.right, disp=pair.disp))
            io.write_image(tmp / "occlusion.png", pair.occlusion.astype(np.uint8) * 255)
            if d.exists():
                shutil.rmtree(d)  # left incomplete by an older writer
            os.replace(tmp, d)  # a scene folder appears complete or not at all
        folders.append(d)
    _write_json(old, {**record, "first_seed": int(first_seed), "count": int(count)})
    return folders


def _report_loop(results, n_todo: int, n_total: int, progress: bool, started: float) -> None:
    for k, (index, n, secs) in enumerate(results, 1):
        if progress:
            print(f"corpus: shard {index + 1}/{n_total} ({n} pairs, {secs:.1f} s); {k}/{n_todo} this run, "
                  f"{time.time() - started:.0f} s elapsed", file=sys.stderr, flush=True)


def _init_worker() -> None:
    import cv2

    cv2.setNumThreads(1)  # one core per worker process


def _make_shard(task) -> tuple[int, int, float]:
    root, index, seed0, n, config_dict = task
    t0 = time.time()
    config = config_from_dict(config_dict)
    h, w = config.height, config.width
    arrays = {
        "left": np.empty((n, h, w, 3), np.uint8), "right": np.empty((n, h, w, 3), np.uint8),
        "disp": np.empty((n, h, w), np.float16), "occlusion": np.empty((n, h, w), bool),
        "seeds": np.arange(seed0, seed0 + n, dtype=np.int64),
    }
    for j in range(n):
        pair = generate(seed0 + j, config)
        arrays["left"][j], arrays["right"][j] = pair.left, pair.right
        arrays["disp"][j], arrays["occlusion"][j] = pair.disp, pair.occlusion
    final = Path(root) / shard_name(index)
    with atomic_file(final) as f:
        np.savez(f, **arrays)
    return index, n, time.time() - t0


def config_from_dict(data: dict) -> SyntheticConfig:
    """A SyntheticConfig from its manifest dict (JSON lists back to tuples; unknown keys ignored; a manifest
    from before the realism options had them all off)."""
    names = {f.name for f in fields(SyntheticConfig)}
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items() if k in names}
    if isinstance(values.get("realism"), dict):
        values["realism"] = Realism(**{k: tuple(v) if isinstance(v, list) else v
                                       for k, v in values["realism"].items()})
    return SyntheticConfig(**values)


def _normalised(record: dict) -> dict:
    """`record` with its config completed to today's fields (so an older manifest compares equal; one from
    before `--photos` used no folder photographs)."""
    if "config" not in record:
        return record
    return {"photos": [], **record, "config": json.loads(json.dumps(asdict(config_from_dict(record["config"]))))}


def _check_compatible(root: Path, manifest: dict) -> None:
    path = root / MANIFEST
    if not path.is_file():
        if any(root.glob("shard_*.npz")):
            raise UserError(f"{root} has shards but no {MANIFEST}: use an empty folder")
        return
    old = _normalised(read_manifest(root))
    diff = changed_keys(old, manifest, ("generator_version", "config", "photos", "first_seed", "count",
                                        "shard_size"))
    if diff:
        raise UserError(f"{root} holds a corpus made with different {', '.join(diff)}; resume with the same "
                        f"arguments or choose another --out")


def changed_keys(stored: dict, new: dict, keys) -> list[str]:
    """The `keys` whose value in the stored JSON record differs from `new`'s (compared as JSON: tuples = lists)."""
    new = json.loads(json.dumps({k: new[k] for k in keys}))
    return [k for k in keys if stored.get(k) != new[k]]


def _shard_ok(path: Path, count: int) -> bool:
    if not path.is_file():
        return False
    try:
        members = open_npz_memmap(path)
    except (OSError, ValueError, zipfile.BadZipFile, struct.error):
        return False
    return all(k in members for k in ARRAYS) and all(members[k].shape[0] == count for k in ARRAYS)


def _write_json(path: Path, data: dict) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(data, indent=1))
    os.replace(tmp, path)


def read_manifest(root: Path) -> dict:
    path = root / MANIFEST
    if not path.is_file():
        raise UserError(f"{root} is not a synthetic corpus (no {MANIFEST}); make one with "
                        f"python -m ivf.data.corpus --out {root} --count N")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise UserError(f"{path} is not valid JSON ({exc.msg})") from exc
    if data.get("format") != FORMAT:
        raise UserError(f"{path} is not an {FORMAT} manifest")
    return data


def open_npz_memmap(path: str | Path) -> dict[str, np.memmap]:
    """Memory-map every member of an uncompressed .npz (as np.savez writes) → {name: read-only array}."""
    path = str(path)
    out = {}
    with zipfile.ZipFile(path) as zf, open(path, "rb") as f:
        for info in zf.infolist():
            if info.compress_type != zipfile.ZIP_STORED:
                raise ValueError(f"{path}: member {info.filename} is compressed; cannot memory-map")
            f.seek(info.header_offset)
            header = f.read(30)
            if header[:4] != b"PK\x03\x04":
                raise ValueError(f"{path}: bad local header for {info.filename}")
            name_len, extra_len = struct.unpack("<HH", header[26:30])
            f.seek(info.header_offset + 30 + name_len + extra_len)
            version = np.lib.format.read_magic(f)
            if version == (1, 0):
                shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
            elif version == (2, 0):
                shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
            else:
                raise ValueError(f"{path}: unsupported .npy version {version}")
            name = info.filename[:-4] if info.filename.endswith(".npy") else info.filename
            out[name] = np.memmap(path, dtype=dtype, mode="r", offset=f.tell(), shape=shape,
                                  order="F" if fortran else "C")
    return out


# --------------------------------------------------------------------------------------------- dataset


def __getattr__(name: str):
    # CorpusDataset lives with the other torch datasets; importing it lazily keeps this module (and the
    # generator worker processes) free of torch.
    if name == "CorpusDataset":
        from ivf.data.datasets import CorpusDataset

        return CorpusDataset
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


# ------------------------------------------------------------------------------------------------- CLI


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m ivf.data.corpus",
                                     description="Pre-generate synthetic stereo pairs to disk (resumable).")
    parser.add_argument("--out", required=True, help="corpus folder (created; rerun to resume)")
    parser.add_argument("--count", type=int, required=True, help="number of pairs")
    parser.add_argument("--height", type=int, default=192)
    parser.add_argument("--width", type=int, default=256)
    parser.add_argument("--max-disp", type=float, default=192.0, help="largest disparity (px at this size)")
    parser.add_argument("--workers", type=int, default=1, help="processes (one core each)")
    parser.add_argument("--shard-size", type=int, default=256, help="pairs per shard file")
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--style", default="plain", choices=("plain", "real"),
                        help="plain: the original generator; real: + textureless and repetitive surfaces, depth-"
                             "distributed disparities, speculars and camera differences (ivf.data.realism.REAL)")
    parser.add_argument("--scene-range-min", type=float, default=SyntheticConfig.scene_range_min, metavar="F",
                        help="each scene's nearest surface lies at max_disp * 2^U(log2 F, 0) (default 1/16): a "
                             "larger F gives more near surfaces (large disparities)")
    parser.add_argument("--photos", action="append", default=[], metavar="DIR",
                        help="a folder of photographs used as textures beside the bundled ones (repeatable; "
                             "the manifest records each file's SHA-1)")
    parser.add_argument("--scenes", action="store_true",
                        help="write scene folders (shared layout) for `ivf eval` instead of training shards")
    args = parser.parse_args(argv)
    try:
        config = SyntheticConfig(height=args.height, width=args.width, max_disp=args.max_disp,
                                 scene_range_min=args.scene_range_min, photo_dirs=tuple(args.photos),
                                 realism=REAL if args.style == "real" else Realism())
        if args.scenes:
            folders = write_scenes(args.out, args.count, config, first_seed=args.first_seed)
            print(f"corpus: {len(folders)} scene folders in {args.out}", file=sys.stderr)
            return 0
        write_corpus(args.out, args.count, config, workers=args.workers, shard_size=args.shard_size,
                     first_seed=args.first_seed)
    except UserError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
