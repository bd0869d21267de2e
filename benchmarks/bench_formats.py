"""Reading speed of the recording formats (docs/formats.md): bags written by ``rosbags`` (tests/bag_writer.py)
and an ``.r3d`` file, from synthetic-room frames.

Per recording: ``open_s`` (topic choice + the index pass over the bag, or the zip's metadata) and ``read_fps``
(frames per second while iterating: deserialising, decoding, pairing). Prints one JSON line.
"""

from __future__ import annotations

import argparse
import io
import json
import sys
import tempfile
import time
import zipfile
from pathlib import Path

import lzfse
from PIL import Image

from opengs_fusion.datasets.r3d import R3DSource
from opengs_fusion.datasets.rosbag import RosbagSource
from opengs_fusion.datasets.synthetic import SyntheticConfig, SyntheticSource

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from bag_writer import BagSpec, write_bag  # noqa: E402


def _timed(src_factory) -> dict[str, float]:  # type: ignore[no-untyped-def]
    t0 = time.perf_counter()
    src = src_factory()
    t1 = time.perf_counter()
    n = sum(1 for _ in src)
    t2 = time.perf_counter()
    return {"open_s": round(t1 - t0, 3), "read_fps": round(n / (t2 - t1), 1), "frames": n}


def _write_r3d(path: Path, n: int) -> Path:
    """An iPhone-like portrait .r3d: 480x640 JPEG colour, 192x256 LZFSE depth, identity poses."""
    hi = SyntheticSource(SyntheticConfig(num_frames=300, width=480, height=640))
    lo = SyntheticSource(SyntheticConfig(num_frames=300, width=192, height=256))
    meta = {"w": 480, "h": 640, "dw": 192, "dh": 256, "fps": 60, "K": hi.K.T.ravel().tolist(),
            "poses": [[0, 0, 0, 1, 0, 0, 0]] * n}
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("metadata", json.dumps(meta))
        for i in range(n):
            buf = io.BytesIO()
            Image.fromarray(hi.frame(i).rgb).save(buf, format="JPEG")
            zf.writestr(f"rgbd/{i}.jpg", buf.getvalue())
            zf.writestr(f"rgbd/{i}.depth", lzfse.compress(lo.frame(i).depth.astype("<f4").tobytes()))
    return path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--size", default="640x480", help="bag image size WxH")
    args = ap.parse_args()
    w, h = (int(v) for v in args.size.lower().split("x"))
    room = SyntheticSource(SyntheticConfig(num_frames=max(300, args.frames), width=w, height=h))
    frames = [room.frame(i) for i in range(args.frames)]
    out: dict[str, object] = {"size": args.size, "frames": args.frames}
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        cases = {"ros1_rgb8_16UC1_tf": BagSpec(), "ros2_sqlite3_rgb8_32FC1_tf": BagSpec(ros2=True, depth="32FC1"),
                 "ros2_mcap_png_16UC1": BagSpec(ros2=True, storage="mcap", color="png", poses=None)}
        for name, spec in cases.items():
            path = write_bag(d / (name if spec.ros2 else f"{name}.bag"), frames, spec)
            out[name] = _timed(lambda p=path: RosbagSource(p))
        r3d = _write_r3d(d / "x.r3d", args.frames)
        out["r3d_480x640_jpeg_192x256_depth"] = _timed(lambda: R3DSource(r3d))
    print(json.dumps(out))


if __name__ == "__main__":
    main()
